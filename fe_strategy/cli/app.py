"""The typer application every command group registers itself on."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="fe-strategy",
    help="Formula E race-strategy study runner (minimum-lap-time optimal control with energy and "
    "battery-thermal limits).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
