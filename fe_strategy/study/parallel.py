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

import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import pickle
import signal
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from fe_strategy.errors import OptionError

__all__ = ["Backend", "DaskBackend", "ProcessBackend", "SerialBackend", "WorkerLost", "make_backend"]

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


class ProcessBackend(Backend):
    """A pool of N local processes (spawned: no state inherited by fork, the same on every platform).  Each
    runs one chain at a time; the pool lives until ``close()``, across ``run`` calls, so a worker builds a
    LapProblem once and re-solves it in every later job of that problem (a job goes to a worker that has
    built its problems when one is free: ``affinity``).  A worker that dies, or raises outside a case, is
    replaced by a fresh process for the next job."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = int(workers)
        self._ctx = mp.get_context("spawn")
        self._pool: list[_Worker] = []
        self.spawned = 0             # worker processes started over the pool's life

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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

    def _hand_out(self, pending: list, busy: dict, chain_fn, affinity) -> None:
        """Give pending jobs to idle workers (a job whose problems a worker has built goes there first),
        then to new ones, up to ``workers`` at once."""
        while pending and len(busy) < self.workers:
            idle = [w for w in self._pool if w not in busy.values()]
            worker = idle[0] if idle else self._spawn()
            pick = next((k for k, (_, job) in enumerate(pending)
                         if affinity is not None and affinity(job) <= worker.keys), 0)
            index, job = pending[pick]
            try:
                worker.jobs.send((index, chain_fn, job))
            except OSError:
                if idle:                    # it died while idle: another takes the job
                    self._retire(worker)
                    continue
                # A new process that died at once: the run reports the job lost, with the exit code.
            pending.pop(pick)
            if affinity is not None:
                worker.keys |= affinity(job)
            busy[index] = worker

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

    def run(self, jobs, chain_fn, affinity=None):
        """``affinity(job)``: a set of keys (problem hashes) a worker keeps built once it has run the job."""
        pending = list(enumerate(jobs))
        busy: dict[int, _Worker] = {}
        finished = False
        try:
            while pending or busy:
                self._hand_out(pending, busy, chain_fn, affinity)
                waiting = [w.events for w in busy.values()] + [w.process.sentinel for w in busy.values()]
                mp_connection.wait(waiting, timeout=POLL_S)
                for index, worker in list(busy.items()):
                    # Alive or not before reading: whatever a dead worker sent is in its pipe by now.
                    alive = worker.process.is_alive()
                    for job_index, kind, payload in self._received(worker):
                        if kind == "event":
                            yield job_index, payload
                            continue
                        busy.pop(job_index, None)
                        if kind == "error":
                            self._retire(worker)
                            yield job_index, WorkerLost(str(payload))
                    if index in busy and not alive:
                        # Dead with its pipe read to the end, and no word that the job ended.
                        busy.pop(index)
                        code = worker.process.exitcode
                        self._retire(worker)
                        yield index, WorkerLost(f"worker process died (exit code {code})")
            finished = True
        finally:
            if not finished:
                # Stopped early (Ctrl-C, or the caller stopped reading): the busy workers are mid-chain.
                for worker in list(self._pool):
                    self._retire(worker)

    def close(self) -> None:
        """Stop every worker: each idle one is told to finish, one that does not within 2 s is terminated."""
        for worker in self._pool:
            try:
                worker.jobs.send(None)
            except OSError:
                pass
        for worker in self._pool:
            worker.process.join(timeout=2)
        for worker in list(self._pool):
            self._retire(worker)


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
