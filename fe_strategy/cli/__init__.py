"""The `fe-strategy` command line: typer commands only, no logic.

Each command group lives in its own module and registers itself on ``fe_strategy.cli.app.app``.
``main`` is the console entry point: it sets the process's thread variables before any numerical
library loads (the library itself never touches the environment), registers the groups and turns a
user error into one line and exit code 2.
"""

from __future__ import annotations

import os
import sys

from fe_strategy.errors import OptionError, UserError

# MUMPS inside IPOPT runs far faster single-threaded on small machines (docs/decisions.md, "Threads").
THREAD_VARIABLES = {"OMP_NUM_THREADS": "1"}


def _register():
    # Imported after the thread variables are set: numpy and casadi read them when they load.
    from fe_strategy.cli import batch, calibrate, car, compare, race, raceplan, solve, surrogate, sweep, track  # noqa: F401
    from fe_strategy.cli.app import app

    return app


def main(argv: list[str] | None = None) -> None:
    """Console entry point."""
    for name, value in THREAD_VARIABLES.items():
        os.environ.setdefault(name, value)  # a user who exports their own value keeps it
    app = _register()
    try:
        app(args=argv)
    except OptionError as exc:  # the library names the argument; the command line names its flag
        print(f"error: {exc.worded_for()}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
