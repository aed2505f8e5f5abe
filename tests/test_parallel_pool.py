"""The process backend's pool (fe_strategy.study.parallel.ProcessBackend): its workers live across jobs and
runs, so a worker re-solves the NLPs it built instead of building them again; a job goes to the worker that
ran its problems before; a worker that dies or raises is replaced, and a run stopped early leaves no process."""

from __future__ import annotations

import threading
import time

from conftest import dying_chain, echo_chain, gated_chain, pid_chain, raising_chain

from fe_strategy.study.parallel import JOB_PRIORITY, ProcessBackend, WorkerLost


def _pids(events):
    return {job_index: event[0] for job_index, event in events}


def test_workers_run_many_jobs_and_outlive_a_run():
    with ProcessBackend(2) as backend:
        first = _pids(backend.run([f"j{i}" for i in range(5)], pid_chain))
        assert sorted(first) == list(range(5))
        assert len(set(first.values())) <= 2 and backend.spawned <= 2
        again = _pids(backend.run(["k0", "k1", "k2"], pid_chain))
        # The second run is served by the same processes: none was started for it.
        assert set(again.values()) <= set(first.values()) and backend.spawned <= 2


def test_a_job_goes_to_the_worker_that_ran_its_problems():
    def affinity(job):
        return {job[0]}          # the job's "problem": its first letter

    with ProcessBackend(2) as backend:
        first = _pids(backend.run(["a1", "b1"], pid_chain, affinity=affinity))
        assert first[0] != first[1]
        # The same problems in the other order: each lands where its problem was built.
        second = _pids(backend.run(["b2", "a2"], pid_chain, affinity=affinity))
        assert second[0] == first[1] and second[1] == first[0]


def test_a_worker_that_dies_or_raises_is_replaced():
    with ProcessBackend(1) as backend:
        lost = list(backend.run([None], dying_chain))
        assert isinstance(lost[-1][1], WorkerLost) and "exit code 3" in lost[-1][1].message
        raised = list(backend.run(["x"], raising_chain))
        assert raised[0] == (0, ("started", "x", None))
        assert isinstance(raised[-1][1], WorkerLost) and "RuntimeError: broken chain" in raised[-1][1].message
        after = _pids(backend.run(["y", "z"], pid_chain))
        assert len(set(after.values())) == 1 and backend.spawned == 3


def test_a_run_stopped_early_leaves_none_of_its_jobs_running(tmp_path):
    gate, log = tmp_path / "gate", tmp_path / "order.log"
    backend = ProcessBackend(2)
    events = backend.run([(f"j{k}", str(gate), str(log)) for k in range(3)], gated_chain)
    next(events)
    _wait_for(lambda: len(backend._busy) == 2)
    processes = [w.process for w in backend._busy]
    events.close()                 # the caller stops reading (Ctrl-C in the runner)
    assert not any(p.is_alive() for p in processes)      # stopped mid-job
    gate.touch()
    # The backend still works afterwards, with new processes; the job still pending then never ran.
    assert sorted(_pids(backend.run(["d"], pid_chain))) == [0]
    assert not log.exists()
    backend.close()
    assert not backend._pool


def _echo_or_die(job):
    return dying_chain(job) if job is None else echo_chain(job)


def test_workers_dying_beside_others_do_not_block_them():
    """A worker killed in the middle of sending spoils only its own pipe: the other workers' events all arrive
    (with one queue shared by the workers, a killed writer could leave its lock held and block them)."""
    jobs = [None if i % 2 else [f"e{i}-{k}" for k in range(50)] for i in range(8)]
    with ProcessBackend(2) as backend:
        by_job = {}
        for index, event in backend.run(jobs, _echo_or_die):
            by_job.setdefault(index, []).append(event)
    for i, job in enumerate(jobs):
        if job is None:
            assert isinstance(by_job[i][-1], WorkerLost)
        else:
            assert by_job[i] == job


def _consume(backend, jobs, chain_fn, priority, into, key):
    """Read a run to its end in a thread of its own, its jobs at ``priority``."""
    def read():
        JOB_PRIORITY.set(priority)
        into[key] = list(backend.run(jobs, chain_fn))
    thread = threading.Thread(target=read)
    thread.start()
    return thread


def _wait_for(condition, timeout_s=60.0):
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        time.sleep(0.01)


def test_runs_from_several_threads_share_the_pool_by_priority(tmp_path):
    """A batch runs its studies side by side, each from its own thread: every run gets its own events and no
    other's, and a free worker takes the pending job of the lowest priority first (then the first submitted),
    whichever thread submitted it."""
    gate, log = tmp_path / "gate", tmp_path / "order.log"
    got = {}
    with ProcessBackend(1) as backend:
        first = _consume(backend, [("a1", str(gate), str(log))], gated_chain, 0, got, "a")
        _wait_for(lambda: len(backend._busy) == 1)          # a1 holds the only worker until the gate opens
        late = _consume(backend, [("b1", None, str(log)), ("b2", None, str(log))], gated_chain, 2, got, "b")
        _wait_for(lambda: len(backend._pending) == 2)
        early = _consume(backend, [("c1", None, str(log))], gated_chain, 1, got, "c")
        _wait_for(lambda: len(backend._pending) == 3)
        gate.touch()
        for thread in (first, late, early):
            thread.join(timeout=120)
    assert log.read_text().split() == ["a1", "c1", "b1", "b2"]
    assert {k: [e for e in events if e[1][0] != "waiting"] for k, events in got.items()} == \
        {"a": [(0, "a1")], "b": [(0, "b1"), (1, "b2")], "c": [(0, "c1")]}


def test_a_run_stopped_in_one_thread_leaves_the_others_running(tmp_path):
    """A run whose reader stops (a study that raised) stops its own worker only: a run beside it in another
    thread gets all of its events.  Closing the pool under a reader (Ctrl-C in a batch) ends that reader
    with an error instead of leaving it waiting."""
    held_gate, gate, log = tmp_path / "held", tmp_path / "gate", tmp_path / "order.log"
    got, errors = {}, []
    stop_reading = threading.Event()

    def read_one_then_stop():
        events = backend.run([("held", str(held_gate), str(log))], gated_chain)
        got["held"] = next(events)
        stop_reading.wait(timeout=120)
        events.close()

    def read_to_the_end():
        try:
            got["closed"] = list(backend.run([("held again", str(held_gate), str(log))], gated_chain))
        except RuntimeError as exc:
            errors.append(str(exc))

    with ProcessBackend(2) as backend:
        holder = threading.Thread(target=read_one_then_stop)
        holder.start()
        _wait_for(lambda: "held" in got)
        held_process = next(iter(backend._busy)).process
        other = _consume(backend, [(f"o{k}", str(gate), str(log)) for k in range(3)], gated_chain, 0, got, "other")
        _wait_for(lambda: len(backend._busy) == 2 and len(backend._pending) == 2)
        stop_reading.set()
        holder.join(timeout=120)
        assert not held_process.is_alive()
        gate.touch()
        other.join(timeout=120)
        assert got["held"] == (0, ("waiting", "held"))
        assert sorted(e for e in got["other"] if e[1][0] != "waiting") == [(0, "o0"), (1, "o1"), (2, "o2")]
        closed = threading.Thread(target=read_to_the_end)
        closed.start()
        _wait_for(lambda: len(backend._busy) == 1 and not backend._pending)
        backend.close()
        closed.join(timeout=60)
    assert not closed.is_alive() and errors and "stopped" in errors[0] and "closed" not in got
    assert sorted(log.read_text().split()) == ["o0", "o1", "o2"]    # neither held job ran past its gate
