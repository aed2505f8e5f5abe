"""Backends that run chains of cases: in this process, or in N local worker processes.

The study runner hands a backend a list of *jobs* (one chain of cases each) and a *chain function*
``chain_fn(job) -> iterator of events``.  The backend runs every job and yields ``(job index, event)``
as the events arrive, in whatever order the workers produce them; only the caller (the parent process)
writes the results file.  A job whose worker dies yields ``(job index, WorkerLost(message))`` once and
no more events.  ``ProcessBackend`` keeps its workers (and the NLPs they built) from job to job and run to
run until ``close()``.

``DaskBackend`` (``fe-strategy sweep --scheduler tcp://HOST:PORT``) implements the same ``Backend.run``
on a Dask distributed cluster: one task per job, its events streamed back through a ``distributed.Queue``
as pickled bytes.  Jobs and events must therefore be picklable; ``chain_fn`` is pickled by reference, so
the workers need fe_strategy installed (the ``cluster`` extra: dask and distributed).
"""

from __future__ import annotations

import contextvars
import itertools
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import pickle
import queue
import signal
import threading
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from fe_strategy.errors import OptionError

__all__ = ["JOB_PRIORITY", "Backend", "DaskBackend", "ProcessBackend", "SerialBackend", "WorkerLost", "make_backend"]

# How often the parent wakes up to check that its workers are alive, s.
POLL_S = 0.5


@dataclass(frozen=True)
class WorkerLost:
    """A job's worker stopped before finishing its chain (crashed, killed, or raised outside a case)."""

    message: str


class Backend(ABC):
    """Runs chains; ``workers`` is how many run at once."""

    workers: int = 1

    @abstractmethod
    def run(self, jobs: Sequence[Any], chain_fn: Callable[[Any], Iterator[Any]],
            affinity: Callable[[Any], set] | None = None) -> Iterator[tuple[int, Any]]:
        """Run ``chain_fn(job)`` for every job; yield (job index, event) as events arrive.  ``affinity(job)``:
        the problems a job builds, for a backend that keeps them built between jobs."""

    def close(self) -> None:  # noqa: B027 -- a no-op by design: most backends hold nothing
        """Release the backend's workers (a no-op where it has none)."""


class SerialBackend(Backend):
    """Every chain in this process, one after the other."""

    workers = 1

    def run(self, jobs, chain_fn, affinity=None):
        for index, job in enumerate(jobs):
            for event in chain_fn(job):
                yield index, event


def _worker_main(jobs, events) -> None:
    """A pool worker: runs the jobs it receives on ``jobs``, one at a time, until it gets None, and sends
    their events on ``events``.  The LapProblems its chains build stay in this process
    (``chains._PROBLEMS``), so a later job of the same problem re-solves them instead of building them again."""
    # The parent owns Ctrl-C: it stops the workers itself, so a worker must not die half-way through a send.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            item = jobs.recv()
        except EOFError:             # the parent has gone
            return
        if item is None:
            return
        index, chain_fn, job = item
        try:
            for event in chain_fn(job):
                events.send((index, "event", event))
        except BaseException as exc:  # report anything, so the parent marks this chain's cases failed
            events.send((index, "error", f"worker process {os.getpid()} stopped: {type(exc).__name__}: {exc}"))
            return                    # and take no more jobs: a fresh process takes the next one
        events.send((index, "done", None))


@dataclass(eq=False)
class _Worker:
    """A worker process and the parent's ends of its two pipes.  A pipe of its own, written by it alone:
    a worker killed in the middle of a send spoils only its own pipe, never another's (a queue shared by
    the workers has a lock that a killed writer can leave held, and then every other worker blocks)."""

    process: Any
    jobs: Any                                  # the parent sends (job index, chain_fn, job) or None
    events: Any                                # the parent receives (job index, kind, payload)
    keys: set = field(default_factory=set)     # affinity keys of the jobs it has run


#: The priority of the jobs this thread (context) hands a ProcessBackend: lower first, then in the order
#: submitted.  A batch that runs its studies side by side gives each study's thread its place in the
#: batch, so the first study's jobs go first and the later studies' fill the workers it leaves idle.
JOB_PRIORITY: contextvars.ContextVar[int] = contextvars.ContextVar("fe_strategy_job_priority", default=0)


@dataclass(eq=False)
class _Run:
    """One ``run`` call: the queue its generator reads ((job index, event), ``_JOB_DONE`` or
    ``_BACKEND_STOPPED``) and what the dispatcher needs of it."""

    chain_fn: Callable
    affinity: Callable | None
    events: queue.Queue = field(default_factory=queue.Queue)
    stopped: threading.Event = field(default_factory=threading.Event)   # cancelled, its workers retired


@dataclass(eq=False)
class _Job:
    run: _Run
    index: int
    job: Any
    order: tuple[int, int]                     # (priority, submission number): the hand-out order


_JOB_DONE = object()
_BACKEND_STOPPED = object()


class ProcessBackend(Backend):
    """A pool of N local processes (spawned: no state inherited by fork, the same on every platform).  Each
    runs one chain at a time; the pool lives until ``close()``, across ``run`` calls, so a worker builds a
    LapProblem once and re-solves it in every later job of that problem (a job goes to a worker that has
    built its problems when one is free: ``affinity``).  A worker that dies, or raises outside a case, is
    replaced by a fresh process for the next job.

    ``run`` may be called from several threads at once (``concurrent_runs``): one dispatcher thread owns the
    workers and their pipes, hands out the pending jobs of every run in order of ``JOB_PRIORITY`` and
    submission, and routes each event to the run it belongs to."""

    concurrent_runs = True

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = int(workers)
        self._ctx = mp.get_context("spawn")
        self._pool: list[_Worker] = []
        self.spawned = 0             # worker processes started over the pool's life
        # Shared with the callers' threads, under the lock: the pending jobs, the runs being cancelled,
        # the dispatcher and the closing flag.  The workers, their pipes and ``_busy`` are the dispatcher's.
        self._lock = threading.Lock()
        self._pending: list[_Job] = []
        self._cancelled: set[_Run] = set()
        self._dispatcher: threading.Thread | None = None
        self._closing = False
        self._failure = ""
        self._busy: dict[_Worker, _Job] = {}
        self._submitted = itertools.count()
        self._wake_in, self._wake_out = mp_connection.Pipe(duplex=False)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- the callers' threads ------------------------------------------------------------------
    def run(self, jobs, chain_fn, affinity=None):
        """``affinity(job)``: a set of keys (problem hashes) a worker keeps built once it has run the job."""
        jobs = list(jobs)
        if not jobs:
            return
        run = _Run(chain_fn, affinity)
        priority = JOB_PRIORITY.get()
        with self._lock:
            if self._closing:
                raise RuntimeError("the process backend is closed")
            self._pending += [_Job(run, i, job, (priority, next(self._submitted))) for i, job in enumerate(jobs)]
            self._pending.sort(key=lambda j: j.order)
            if self._dispatcher is None:
                self._dispatcher = threading.Thread(target=self._dispatch, name="fe-strategy-pool", daemon=True)
                self._dispatcher.start()
        self._wake()
        remaining = len(jobs)
        finished = False
        try:
            while remaining:
                try:
                    item = run.events.get(timeout=POLL_S)    # a timeout, so Ctrl-C reaches the main thread
                except queue.Empty:
                    continue
                if item is _JOB_DONE:
                    remaining -= 1
                elif item is _BACKEND_STOPPED:
                    raise RuntimeError(f"the process backend stopped: {self._failure or 'closed'}")
                else:
                    yield item
            finished = True
        finally:
            if not finished:
                self._cancel(run)

    def _cancel(self, run: _Run) -> None:
        """A run stopped early (Ctrl-C, or its caller stopped reading): its pending jobs are dropped, and the
        workers busy with its jobs (mid-chain) are stopped before this returns."""
        with self._lock:
            self._pending = [j for j in self._pending if j.run is not run]
            dispatching = self._dispatcher is not None and self._dispatcher.is_alive()
            if dispatching:
                self._cancelled.add(run)
        if dispatching:
            self._wake()
            while not run.stopped.wait(timeout=POLL_S) and self._dispatcher.is_alive():
                pass

    def _wake(self) -> None:
        try:
            self._wake_out.send(None)
        except OSError:
            pass

    def close(self) -> None:
        """Stop the dispatcher and every worker: each idle one is told to finish, one that does not within 2 s
        is terminated.  A run still reading gets RuntimeError."""
        with self._lock:
            self._closing = True
            dispatcher = self._dispatcher
        if dispatcher is not None:
            self._wake()
            dispatcher.join()
        for worker in self._pool:
            try:
                worker.jobs.send(None)
            except OSError:
                pass
        for worker in self._pool:
            worker.process.join(timeout=2)
        for worker in list(self._pool):
            self._retire(worker)

    # ---- the dispatcher thread -----------------------------------------------------------------
    def _dispatch(self) -> None:
        try:
            while True:
                with self._lock:
                    if self._closing:
                        break
                    self._stop_cancelled()
                    self._hand_out()
                busy = list(self._busy)
                waiting = [self._wake_in] + [w.events for w in busy] + [w.process.sentinel for w in busy]
                if self._wake_in in mp_connection.wait(waiting, timeout=POLL_S):
                    while self._wake_in.poll():
                        self._wake_in.recv()
                for worker in busy:
                    self._read(worker)
        except BaseException as exc:  # a bug here must not leave the runs waiting for ever
            self._failure = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            self._stop_everything()

    def _stop_everything(self) -> None:
        """The dispatcher's end (close, or a crash): busy workers stopped, every waiting run told."""
        with self._lock:
            self._closing = True
            runs = {j.run for j in self._pending} | {j.run for j in self._busy.values()} | self._cancelled
            self._pending.clear()
            for worker in list(self._busy):
                del self._busy[worker]
                self._retire(worker)
            for run in runs:
                run.stopped.set()
                run.events.put(_BACKEND_STOPPED)
            self._cancelled.clear()

    def _stop_cancelled(self) -> None:
        """Retire the workers busy with a cancelled run's jobs, then tell the run it has stopped."""
        for worker, job in list(self._busy.items()):
            if job.run in self._cancelled:
                del self._busy[worker]
                self._retire(worker)
        for run in self._cancelled:
            run.stopped.set()
        self._cancelled.clear()

    def _spawn(self) -> _Worker:
        jobs_out, jobs_in = self._ctx.Pipe(duplex=False)
        events_out, events_in = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_worker_main, args=(jobs_out, events_in), daemon=True,
                                 name=f"fe-strategy-worker-{self.spawned}")
        proc.start()
        # The child's ends are closed here, so a dead child reads as end-of-file on its events pipe.
        jobs_out.close()
        events_in.close()
        self.spawned += 1
        worker = _Worker(proc, jobs_in, events_out)
        self._pool.append(worker)
        return worker

    def _retire(self, worker: _Worker) -> None:
        if worker in self._pool:
            self._pool.remove(worker)
        if worker.process.is_alive():
            worker.process.terminate()
        worker.process.join(timeout=10)
        worker.jobs.close()
        worker.events.close()

    def _hand_out(self) -> None:
        """Give pending jobs to idle workers, then to new ones, up to ``workers`` at once: the first job in
        hand-out order, or, among the jobs of its priority, one whose problems the worker has built."""
        while self._pending and len(self._busy) < self.workers:
            idle = [w for w in self._pool if w not in self._busy]
            worker = idle[0] if idle else self._spawn()
            top = self._pending[0].order[0]
            pick = next((k for k, j in enumerate(self._pending) if j.order[0] == top and j.run.affinity is not None
                         and j.run.affinity(j.job) <= worker.keys), 0)
            job = self._pending[pick]
            try:
                worker.jobs.send((job.index, job.run.chain_fn, job.job))
            except OSError:
                if idle:                    # it died while idle: another takes the job
                    self._retire(worker)
                    continue
                # A new process that died at once: the job is reported lost, with the exit code.
            self._pending.pop(pick)
            if job.run.affinity is not None:
                worker.keys |= job.run.affinity(job.job)
            self._busy[worker] = job

    @staticmethod
    def _received(worker: _Worker) -> list:
        """The messages waiting on a worker's pipe (none more once it reads as closed)."""
        out = []
        try:
            while worker.events.poll():
                out.append(worker.events.recv())
        except (EOFError, OSError):
            pass
        return out

    def _read(self, worker: _Worker) -> None:
        """Route what a busy worker sent to its run; a job that ended (done, raised, or its worker died) is
        marked done for its run."""
        job = self._busy.get(worker)
        if job is None:
            return
        # Alive or not before reading: whatever a dead worker sent is in its pipe by now.
        alive = worker.process.is_alive()
        for job_index, kind, payload in self._received(worker):
            if kind == "event":
                job.run.events.put((job_index, payload))
                continue
            self._busy.pop(worker, None)
            if kind == "error":
                self._retire(worker)
                job.run.events.put((job_index, WorkerLost(str(payload))))
            job.run.events.put(_JOB_DONE)
            return
        if not alive:
            # Dead with its pipe read to the end, and no word that the job ended.
            self._busy.pop(worker, None)
            code = worker.process.exitcode
            self._retire(worker)
            job.run.events.put((job.index, WorkerLost(f"worker process died (exit code {code})")))
            job.run.events.put(_JOB_DONE)


def make_backend(workers: int, scheduler: str | None = None) -> Backend:
    """Serial for one worker, else a pool of local processes; a Dask cluster when ``scheduler`` is given."""
    if scheduler is not None:
        return DaskBackend(scheduler)
    return SerialBackend() if workers <= 1 else ProcessBackend(workers)


# ------------------------------------------------------------------------------------------------------
# Dask distributed

#: How long to wait for the scheduler before giving up, s.
CONNECT_TIMEOUT_S = 20
SCHEDULER_SCHEMES = ("tcp://", "tls://", "ws://", "wss://", "inproc://", "ucx://")


def check_scheduler_address(address: str) -> str:
    """The address as given, or a one-line UserError unless it looks like ``tcp://HOST:PORT``."""
    text = str(address).strip()
    scheme = next((s for s in SCHEDULER_SCHEMES if text.startswith(s)), None)
    rest = text[len(scheme):] if scheme else ""
    host, _, port = rest.rpartition(":")
    if scheme is None or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise OptionError("scheduler", f"{{option}} {address!r}: not a Dask scheduler address; give tcp://HOST:PORT "
                        "(e.g. tcp://10.0.0.5:8786, as printed by `dask scheduler`)")
    return text


def _dask_chain(chain_fn, job, index: int, queue_name: str) -> int:
    """Runs on a Dask worker: the chain's events go into the named queue as pickled bytes (a queue holds
    msgpack data only); returns the job index once the chain is done."""
    from distributed import Queue

    q = Queue(queue_name)
    for event in chain_fn(job):
        q.put(pickle.dumps((index, event), protocol=pickle.HIGHEST_PROTOCOL))
    return index


class DaskBackend(Backend):
    """Chains as tasks on a Dask distributed cluster (one task per chain, events streamed back).

    ``workers`` is the number of worker threads of the cluster once connected (``connect()``): how many
    chains run at once.  A chain whose task fails (its worker died, or the task raised) yields
    ``WorkerLost``.  Dask may re-run a chain whose worker died on another worker; its cases are then
    stored again, with the same results.
    """

    def __init__(self, address: str, client=None):
        self.address = check_scheduler_address(address) if client is None else address
        self._client = client
        self._owns_client = client is None
        self.workers = 1

    def connect(self):
        """The distributed.Client (connecting on first use); sets ``workers`` from the cluster."""
        if self._client is None:
            try:
                from distributed import Client
            except ImportError:
                raise OptionError("scheduler", "{option} needs Dask: install the cluster extra (pip install "
                                "'fe-strategy[cluster]', or `make test`)") from None
            try:
                self._client = Client(self.address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise OptionError("scheduler", f"{{option}} {self.address}: cannot connect to a Dask scheduler there "
                                f"({' '.join(str(exc).split()) or type(exc).__name__}); start one with "
                                "`dask scheduler` and workers with `dask worker ADDRESS`") from None
        threads = sum(self._client.nthreads().values())
        if threads < 1:
            raise OptionError("scheduler", f"{{option}} {self.address}: the cluster has no workers; start some with "
                            f"`dask worker {self.address}`")
        self.workers = threads
        return self._client

    def close(self) -> None:
        if self._client is not None and self._owns_client:
            self._client.close()
            self._client = None

    def run(self, jobs, chain_fn, affinity=None):
        from distributed import Queue

        client = self.connect()
        name = f"fe-strategy-{uuid.uuid4().hex}"
        events = Queue(name, client=client)
        futures = {client.submit(_dask_chain, chain_fn, job, index, name, key=f"{name}-chain-{index}",
                                 pure=False): index for index, job in enumerate(jobs)}
        try:
            while futures:
                try:
                    batch = [events.get(timeout=POLL_S)]
                except TimeoutError:
                    batch = []
                    done = [f for f in futures if f.done()]
                    if done:
                        # A finished task put all its events before returning: collect them first.
                        batch = list(events.get(batch=True))
                        for fut in done:
                            index = futures.pop(fut)
                            if fut.status != "finished":
                                try:
                                    why = f"{type(fut.exception()).__name__}: {fut.exception()}"
                                except Exception as exc:  # cancelled
                                    why = f"{type(exc).__name__}"
                                batch.append(pickle.dumps((index, WorkerLost(
                                    f"dask task of chain {index} stopped ({' '.join(why.split())})"))))
                for item in batch:
                    yield pickle.loads(item)
        finally:
            for fut in futures:
                fut.cancel()
            self.close()
