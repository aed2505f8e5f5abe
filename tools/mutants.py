"""Mutation check (issue 16, item 4): deliberate breakages that the fast tests must catch.

Each entry of ``MUTANTS`` is one breakage: a file of the package, an exact piece of its text, what
replaces it, and what the breakage means.  The text must occur exactly once in the file (the run stops
with exit code 2 if the code changed and an entry no longer matches: update the entry, never drop it
silently).  For every mutant, one at a time:

1. the repository (package, tests, pyproject, studies, docs ...; not .venv, .git, results) is copied once
   to a scratch folder, and the mutant's file is rewritten there (the work tree is never touched);
2. the fast tests (``-m "not slow" -x -q``) run in the scratch folder with ``PYTHONPATH`` at the copy, so
   the mutated package is imported, not the work tree (each run prints ``fe_strategy.__file__`` and the
   script checks it lies in the copy), with ``FE_STRATEGY_CODEGEN=0`` (no C compile per mutant);
3. the mutant is *caught* if a test fails (or errors, or the run times out) and *survives* if they pass.

By default a mutant runs only the test files listed with it (the full fast suite takes about five
minutes, and a surviving mutant would run all of it); ``--full`` runs the whole fast suite for every
mutant.  Before the mutants, the same selection runs on the unmutated copy and must pass.

Exit code: 0 every mutant caught, 1 some mutant survived, 2 the check itself could not run (an entry
does not match, the baseline fails, the package was imported from the wrong place).

    python tools/mutants.py              # every mutant, its own test files
    python tools/mutants.py --full       # every mutant, the whole fast suite
    python tools/mutants.py --only b1 h  # some mutants
    python tools/mutants.py --all        # without -x: every test that catches each mutant
    python tools/mutants.py --list       # the list, no runs
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "fe_strategy"
# Not copied to the scratch folder: the environment, history, outputs and caches.
IGNORE = shutil.ignore_patterns(".venv", ".git", "results", "build", "*.egg-info", "__pycache__", ".pytest_cache",
                                ".ruff_cache", "*.pyc", "*.h5.tmp*")
PYTEST_ARGS = ("-m", "not slow", "-q", "-p", "no:cacheprovider", "-rfE")
TIMEOUT_S = 900.0


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    file: str              # relative to the repository
    old: str               # exact text, must occur exactly once in the file
    new: str
    description: str
    tests: tuple[str, ...]  # the fast test files that run against it (unless --full)


GUARDS_OCP = "tests/test_guards_ocp.py"
GUARDS_STORE = "tests/test_guards_store.py"

MUTANTS: tuple[Mutant, ...] = (
    Mutant(
        "a", "fe_strategy/ocp/dynamics.py",
        '"energy": sf * e["power_ress"],',
        '"energy": sf * ca.fabs(e["power_ress"]),',
        "regenerated energy counted with the wrong sign in the energy state (abs(P_RESS) integrated: regen "
        "adds to the energy used instead of returning it)",
        (GUARDS_OCP, "tests/test_vehicle.py", "tests/test_powertrain.py"),
    ),
    Mutant(
        "b1", "fe_strategy/ocp/transcription.py",
        "periodic_rows = [self.state_row[n] for n in variables.PERIODIC if n in self.state_row]",
        "periodic_rows = []",
        "the periodicity constraint dropped (no rows X_end - X_start = 0)",
        (GUARDS_OCP,),
    ),
    Mutant(
        "b2", "fe_strategy/ocp/transcription.py",
        "periodic = Xs[periodic_rows, N - 1] - Xs[periodic_rows, 0]",
        "periodic = 0 * (Xs[periodic_rows, N - 1] - Xs[periodic_rows, 0])",
        "the periodicity constraint dropped while its rows stay (every periodicity residual identically zero)",
        (GUARDS_OCP,),
    ),
    Mutant(
        "c", "fe_strategy/ocp/variables.py",
        "upper[row, -1] = cap * var.cap_factor",
        "upper[row, -2] = cap * var.cap_factor",
        "the energy (and temperature-rise) cap applied at the last node but one instead of the lap's end",
        (GUARDS_OCP,),
    ),
    Mutant(
        "d1", "fe_strategy/strategy/stint_plan.py",
        "m = len(crossings_s) - extra_laps",
        "m = len(crossings_s) - extra_laps - 1",
        "the race planner's extra-lap rule off by one in the time window of eq. 54b/55 (race_window_ok)",
        ("tests/test_raceplan.py",),
    ),
    Mutant(
        "d2", "fe_strategy/strategy/stint_plan.py",
        "    m = laps - extra_laps\n",
        "    m = laps - extra_laps + 1\n",
        "the race planner's extra-lap rule off by one in the lap-time band it searches (lap_time_window_s)",
        ("tests/test_raceplan.py",),
    ),
    Mutant(
        "d3", "fe_strategy/strategy/stint_plan.py",
        "m = len(crossings_s) - extra_laps",
        "m = len(crossings_s) - max(extra_laps - 1, 0)",
        "the extra-lap rule one lap short only when there are extra laps (race_window_ok: '45 minutes plus one "
        "lap' checked as 45 minutes)",
        ("tests/test_raceplan.py",),
    ),
    Mutant(
        "d4", "fe_strategy/strategy/stint_plan.py",
        "    m = laps - extra_laps\n",
        "    m = laps - max(extra_laps - 1, 0)\n",
        "the extra-lap rule one lap short only when there are extra laps (lap_time_window_s: the planner "
        "searches the 45-minute band for a '45 minutes plus one lap' race)",
        ("tests/test_raceplan.py",),
    ),
    Mutant(
        "e", "fe_strategy/model/tyre.py",
        "    rho = _rho(kappa_n, alpha_n, eps)\n"
        "    mu_x = friction_coefficient(mu_x_max, tyre.shape_x, rho)   # eq. 25\n"
        "    mu_y = friction_coefficient(mu_y_max, tyre.shape_y, rho)   # eq. 26\n"
        "    fx = mu_x * fz * kappa_n / rho                   # eq. 13\n"
        "    fy = mu_y * fz * alpha_n / rho                   # eq. 14\n",
        "    rho_x = _rho(kappa_n, 0.0 * alpha_n, eps)\n"
        "    rho_y = _rho(0.0 * kappa_n, alpha_n, eps)\n"
        "    fx = friction_coefficient(mu_x_max, tyre.shape_x, rho_x) * fz * kappa_n / rho_x\n"
        "    fy = friction_coefficient(mu_y_max, tyre.shape_y, rho_y) * fz * alpha_n / rho_y\n",
        "the combined-slip tyre law replaced by independent longitudinal and lateral limits (each force from "
        "its own slip only: no friction ellipse)",
        ("tests/test_guards_model.py", "tests/test_tyre.py", "tests/test_vehicle.py"),
    ),
    Mutant(
        "f1", "fe_strategy/model/battery.py",
        "return (q_irr + q_rev - q_cool) / thermal_mass_jk(car)",
        "return (q_irr + q_rev + q_cool) / thermal_mass_jk(car)",
        "the heat balance's cooling sign flipped in dT_b/dt (eq. 43, 50): cooling heats the battery",
        ("tests/test_battery.py",),
    ),
    Mutant(
        "f2", "fe_strategy/model/battery.py",
        "return cooling_wk * (t_batt_k - t_ambient_k)",
        "return cooling_wk * (t_ambient_k - t_batt_k)",
        "the cooling heat's sign flipped in Q_ht (eq. 50): a battery above ambient gains heat from the air",
        ("tests/test_battery.py",),
    ),
    Mutant(
        "g", "fe_strategy/study/store.py",
        "        with h5py.File(tmp, \"w\") as dst:\n"
        "            if exists:\n"
        "                with h5py.File(path, \"r\") as src:\n"
        "                    for key, value in src.attrs.items():\n"
        "                        dst.attrs[key] = value\n"
        "                    for name in src:\n"
        "                        src.copy(src[name], dst, name=name)\n"
        "            _new_file_attrs(dst, study_name or _attr(dst, \"study_name\"))\n"
        "            dst.require_group(CASES_GROUP)\n"
        "            yield dst\n"
        "            dst.flush()\n"
        "        with open(tmp, \"rb\") as fh:\n"
        "            os.fsync(fh.fileno())\n"
        "        os.replace(tmp, path)\n",
        "        tmp.unlink()\n"
        "        with h5py.File(path, \"a\") as dst:\n"
        "            _new_file_attrs(dst, study_name or _attr(dst, \"study_name\"))\n"
        "            dst.require_group(CASES_GROUP)\n"
        "            yield dst\n"
        "            dst.flush()\n",
        "the HDF5 write made non-atomic: the results file is updated in place instead of a temporary copy "
        "renamed over it",
        (GUARDS_STORE, "tests/test_results.py"),
    ),
    Mutant(
        "h", "fe_strategy/study/store.py",
        'fields = {k: v for k, v in case.fields.items() if k != "car"}',
        'fields = {k: v for k, v in case.fields.items() if k not in ("car", "resistance_scale")}',
        "the spec hash ignoring one condition (resistance_scale): a stored case is reused after that "
        "condition changed",
        (GUARDS_STORE, "tests/test_runner.py"),
    ),
)


# ----------------------------------------------------------------------------------------------------


class CheckError(Exception):
    """The check itself cannot run (exit code 2)."""


def mutated_text(mutant: Mutant, root: Path) -> tuple[str, str]:
    """(original, mutated) text of the mutant's file under ``root``; CheckError unless ``old`` occurs once."""
    path = root / mutant.file
    if not path.is_file():
        raise CheckError(f"mutant {mutant.name}: {mutant.file} does not exist; update tools/mutants.py")
    text = path.read_text()
    count = text.count(mutant.old)
    if count != 1:
        raise CheckError(f"mutant {mutant.name}: its text occurs {count} times in {mutant.file} (must be exactly "
                         f"once); the code changed, update the entry in tools/mutants.py:\n{mutant.old}")
    return text, text.replace(mutant.old, mutant.new, 1)


def make_scratch() -> Path:
    scratch = Path(tempfile.mkdtemp(prefix="fe-mutants-"))
    root = scratch / "repo"
    shutil.copytree(REPO, root, ignore=IGNORE)
    return root


def run_tests(root: Path, tests: list[str], timeout_s: float, stop_first: bool = True) -> dict:
    """Run pytest on ``tests`` in ``root`` with the copy's package first on the path."""
    env = dict(os.environ)
    env.update({"PYTHONPATH": str(root), "FE_STRATEGY_CODEGEN": "0", "PYTHONDONTWRITEBYTECODE": "1",
                "OMP_NUM_THREADS": env.get("OMP_NUM_THREADS", "1")})
    # The package is imported in the pytest process itself, before the tests, and its location printed.
    code = ("import sys, fe_strategy, pytest; print('fe_strategy.__file__ =', fe_strategy.__file__, flush=True); "
            "sys.exit(pytest.main(sys.argv[1:]))")
    cmd = [sys.executable, "-c", code, *PYTEST_ARGS, *(["-x"] if stop_first else []), *tests]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=timeout_s)
        out, rc = proc.stdout + proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        out = (exc.stdout or b"").decode(errors="replace") if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        rc = None
    wall = time.perf_counter() - t0
    m = re.search(r"^fe_strategy\.__file__ = (.+)$", out, re.M)
    imported = m.group(1).strip() if m else ""
    if not imported or not Path(imported).resolve().is_relative_to(root.resolve()):
        raise CheckError(f"the tests imported fe_strategy from {imported or '(not printed)'}, not from the copy "
                         f"{root}; output:\n{out[-3000:]}")
    failed = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", out, re.M)
    summary = [ln for ln in out.strip().splitlines() if re.search(r"\b(passed|failed|error|no tests ran)\b", ln)]
    return {"rc": rc, "wall_s": wall, "imported": imported, "failed": failed, "output": out,
            "summary": summary[-1] if summary else ""}


def verdict(result: dict) -> str:
    rc = result["rc"]
    if rc is None:
        return "caught (timeout)"
    if rc == 0:
        return "SURVIVED"
    if rc == 1:
        return "caught"
    if rc == 2:
        return "caught (collection error or interrupted)"
    raise CheckError(f"pytest exited with code {rc}; output:\n{result['output'][-3000:]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run these mutants only")
    ap.add_argument("--full", action="store_true", help="run the whole fast suite for every mutant")
    ap.add_argument("--list", action="store_true", help="print the mutants and exit")
    ap.add_argument("--all", action="store_true", help="without -x: list every test that catches each mutant")
    ap.add_argument("--keep", action="store_true", help="keep the scratch copy")
    ap.add_argument("--timeout", type=float, default=TIMEOUT_S, help="seconds per pytest run (default %(default)s)")
    args = ap.parse_args(argv)

    chosen = list(MUTANTS)
    if args.only:
        unknown = sorted(set(args.only) - {m.name for m in MUTANTS})
        if unknown:
            print(f"unknown mutant(s): {', '.join(unknown)}; known: {', '.join(m.name for m in MUTANTS)}")
            return 2
        chosen = [m for m in MUTANTS if m.name in args.only]
    if args.list:
        for m in chosen:
            print(f"{m.name:3s} {m.file}: {m.description}\n    tests: {', '.join(m.tests)}")
        return 0

    t_start = time.perf_counter()
    root = make_scratch()
    print(f"scratch copy: {root}")
    try:
        for m in chosen:          # every entry must still match before anything runs
            mutated_text(m, root)
        selections = {m.name: ([] if args.full else list(m.tests)) for m in chosen}
        baseline_tests = [] if args.full else sorted({t for m in chosen for t in m.tests})
        print(f"baseline (unmutated copy): {' '.join(baseline_tests) or 'the whole fast suite'}", flush=True)
        base = run_tests(root, baseline_tests, args.timeout)
        print(f"  fe_strategy imported from {base['imported']}")
        print(f"  {base['summary']} [{base['wall_s']:.0f} s]", flush=True)
        if base["rc"] != 0:
            raise CheckError(f"the tests fail without a mutant; fix them first:\n{base['output'][-3000:]}")

        rows = []
        for m in chosen:
            path = root / m.file
            original, mutated = mutated_text(m, root)
            path.write_text(mutated)
            try:
                res = run_tests(root, selections[m.name], args.timeout, stop_first=not args.all)
            finally:
                path.write_text(original)
            v = verdict(res)
            by = ", ".join(res["failed"]) if res["failed"] else "-"
            rows.append((m, v, by, res["wall_s"]))
            print(f"mutant {m.name:3s} {v:9s} [{res['wall_s']:4.0f} s] {m.description}", flush=True)
            print(f"    imported {res['imported']}; caught by: {by}", flush=True)
            if v == "SURVIVED":
                print(f"    {res['summary']}")
    except CheckError as exc:
        print(f"mutation check could not run: {exc}")
        return 2
    finally:
        if args.keep:
            print(f"kept {root}")
        else:
            shutil.rmtree(root.parent, ignore_errors=True)

    survived = [m.name for m, v, _, _ in rows if v == "SURVIVED"]
    total = time.perf_counter() - t_start
    print(f"\n{time.strftime('%Y-%m-%d %H:%M')}: {len(rows) - len(survived)} of {len(rows)} mutants caught "
          f"({'whole fast suite' if args.full else 'listed test files'}), {total:.0f} s in all")
    print("| mutant | breakage | caught by | s |\n|---|---|---|---|")
    for m, v, by, wall in rows:
        cell = by if v == "caught" else ("**survived**" if v == "SURVIVED" else f"{v}: {by}")
        print(f"| {m.name} | {m.description.replace('|', '/')} | {cell} | {wall:.0f} |")
    if survived:
        print(f"\nSURVIVED: {', '.join(survived)}: no test caught these breakages; add a test that would")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
