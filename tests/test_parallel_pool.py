"""The process backend's pool (fe_strategy.study.parallel.ProcessBackend): its workers live across jobs and
runs, so a worker re-solves the NLPs it built instead of building them again; a job goes to the worker that
ran its problems before; a worker that dies or raises is replaced, and a run stopped early leaves no process."""

from __future__ import annotations

from conftest import dying_chain, echo_chain, pid_chain, raising_chain

from fe_strategy.study.parallel import ProcessBackend, WorkerLost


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


def test_a_run_stopped_early_leaves_no_worker_running():
    backend = ProcessBackend(2)
    events = backend.run(["a", "b", "c"], pid_chain)
    next(events)
    processes = [w.process for w in backend._pool]
    events.close()                 # the caller stops reading (Ctrl-C in the runner)
    assert processes and not any(p.is_alive() for p in processes)
    # The backend still works afterwards, with new processes.
    assert sorted(_pids(backend.run(["d"], pid_chain))) == [0]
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
