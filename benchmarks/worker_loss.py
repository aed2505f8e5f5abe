"""How long the local process backend takes to notice a worker that died, and to run a few short jobs.

    python benchmarks/worker_loss.py [--repeats 5] [--workers 2]

Each repeat runs three jobs on ``ProcessBackend(workers)``: two that yield their items, one whose worker
process exits at once (``os._exit(3)``, as a crash or the kernel's OOM killer would end it).  Prints one
JSON object: per repeat the wall time to the ``WorkerLost`` report and to the end of the run, and their
medians.  The parent polls its workers every ``parallel.POLL_S``, and every worker is a spawned
interpreter that imports fe_strategy, so the times are those of process start-up on this machine; this
replaces the wall-clock assert the dead-worker test once had (a busy machine made it flaky).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def echo_chain(job):
    yield from job


def dying_chain(job):
    yield ("started", "x", None)
    os._exit(3)


def dispatch(job):
    return dying_chain(job) if job is None else echo_chain(job)


def one_run(workers: int) -> dict:
    from fe_strategy.study.parallel import ProcessBackend, WorkerLost

    t0 = time.perf_counter()
    lost_s = None
    for _, event in ProcessBackend(workers).run([["a1", "a2"], None, ["c1"]], dispatch):
        if isinstance(event, WorkerLost) and lost_s is None:
            lost_s = time.perf_counter() - t0
    return {"worker_lost_s": round(lost_s, 3) if lost_s is not None else None,
            "total_s": round(time.perf_counter() - t0, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    from fe_strategy.study.parallel import POLL_S

    runs = [one_run(args.workers) for _ in range(args.repeats)]
    lost = [r["worker_lost_s"] for r in runs if r["worker_lost_s"] is not None]
    print(json.dumps({
        "workers": args.workers, "poll_s": POLL_S, "cpus": os.cpu_count(), "python": platform.python_version(),
        "runs": runs,
        "median_worker_lost_s": round(statistics.median(lost), 3) if lost else None,
        "median_total_s": round(statistics.median(r["total_s"] for r in runs), 3),
        "every_loss_reported": len(lost) == len(runs),
    }, indent=1))


if __name__ == "__main__":
    main()
