"""Backends that run chains of cases: in this process, or in N local worker processes.

The study runner hands a backend a list of *jobs* (one chain of cases each) and a *chain function*
``chain_fn(job) -> iterator of events``.  The backend runs every job and yields ``(job index, event)``
as the events arrive, in whatever order the workers produce them; only the caller (the parent process)
writes the results file.  A job whose worker dies yields ``(job index, WorkerLost(message))`` once and
no more events.

``DaskBackend`` (``fe-strategy sweep --scheduler tcp://HOST:PORT``) implements the same ``Backend.run``
on a Dask distributed cluster: one task per job, its events streamed back through a ``distributed.Queue``
as pickled bytes.  Jobs and events must therefore be picklable; ``chain_fn`` is pickled by reference, so
the workers need fe_strategy installed (the ``cluster`` extra: dask and distributed).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import queue as queue_mod
import signal
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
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
    def run(self, jobs: Sequence[Any], chain_fn: Callable[[Any], Iterator[Any]]) -> Iterator[tuple[int, Any]]:
        """Run ``chain_fn(job)`` for every job; yield (job index, event) as events arrive."""


class SerialBackend(Backend):
    """Every chain in this process, one after the other."""

    workers = 1

    def run(self, jobs, chain_fn):
        for index, job in enumerate(jobs):
            for event in chain_fn(job):
                yield index, event


def _worker_main(chain_fn, job, index: int, out) -> None:
    # The parent owns Ctrl-C: it stops the workers itself, so a worker must not die half-way through a put.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for event in chain_fn(job):
            out.put((index, "event", event))
        out.put((index, "done", None))
    except BaseException as exc:  # report anything, so the parent marks this chain's cases failed
        out.put((index, "error", f"worker process {os.getpid()} stopped: {type(exc).__name__}: {exc}"))


class ProcessBackend(Backend):
    """N local processes (spawned: no state inherited by fork, the same on every platform); each runs one
    chain at a time and builds its own LapProblem."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = int(workers)

    def run(self, jobs, chain_fn):
        ctx = mp.get_context("spawn")
        events = ctx.Queue()
        pending = list(enumerate(jobs))
        running: dict[int, Any] = {}
        try:
            while pending or running:
                while pending and len(running) < self.workers:
                    index, job = pending.pop(0)
                    proc = ctx.Process(target=_worker_main, args=(chain_fn, job, index, events), daemon=True,
                                       name=f"fe-strategy-worker-{index}")
                    proc.start()
                    running[index] = proc
                try:
                    messages = [events.get(timeout=POLL_S)]
                except queue_mod.Empty:
                    messages = []
                    dead = [i for i, p in running.items() if not p.is_alive()]
                    if dead:
                        # A worker that exited normally has flushed its last messages into the pipe first.
                        messages = _drain(events)
                        seen_end = {m[0] for m in messages if m[1] in ("done", "error")}
                        for i in dead:
                            if i not in seen_end:
                                code = running[i].exitcode
                                messages.append((i, "error", f"worker process died (exit code {code})"))
                for index, kind, payload in messages:
                    if kind == "event":
                        yield index, payload
                        continue
                    proc = running.pop(index, None)
                    if proc is not None:
                        proc.join(timeout=10)
                    if kind == "error":
                        yield index, WorkerLost(str(payload))
        finally:
            for proc in running.values():
                if proc.is_alive():
                    proc.terminate()
            for proc in running.values():
                proc.join(timeout=10)
            events.close()
            events.join_thread()


def _drain(q) -> list:
    out = []
    while True:
        try:
            out.append(q.get(timeout=0.05))
        except queue_mod.Empty:
            return out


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

    def run(self, jobs, chain_fn):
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
