"""`fe-strategy car ...`: the shipped cars, and one car's parameters and simulated performance."""

from __future__ import annotations

import json
import math

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.data.cars import Car, load_car, shipped_cars
from fe_strategy.model import simulate

car_app = typer.Typer(help="Cars: list the shipped cars, show a car's parameters and performance.",
                      no_args_is_help=True)
app.add_typer(car_app, name="car")

_PERFORMANCE_ROWS = (
    ("accel_0_100_s", "0-100 km/h", "s", "{:.2f}"),
    ("top_speed_kmh", "top speed", "km/h", "{:.1f}"),
    ("max_lateral_g", "peak steady lateral acceleration", "g", "{:.2f}"),
)


@car_app.command("list")
def list_cars() -> None:
    """List the shipped cars with their description."""
    table = Table(title="Shipped cars (use the name or a path to a car .toml file)")
    table.add_column("name", style="bold")
    table.add_column("description")
    for name in shipped_cars():
        table.add_row(name, escape(load_car(name).description))
    Console().print(table)


@car_app.command("info")
def info(
    name_or_path: str = typer.Argument(..., metavar="NAME_OR_PATH",
                                       help="A shipped car name or a car .toml file."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object (parameters, performance)."),
) -> None:
    """A car's parameters (value, unit, source) and its simulated performance at qualifying power."""
    car = load_car(name_or_path)
    perf = simulate.performance(car)
    if as_json:
        payload = {"name": car.name, "description": car.description, "parameters": car.parameters(),
                   "performance": _finite_or_none(perf)}
        typer.echo(json.dumps(payload, allow_nan=False))
        return
    _print_info(car, perf)


def _finite_or_none(value):
    """JSON has no NaN: a failed simulation figure is printed as null."""
    if isinstance(value, dict):
        return {str(k): _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, int | float):
        return float(value) if math.isfinite(value) else None
    return value


def _print_info(car: Car, perf: dict) -> None:
    console = Console()
    console.print(f"[bold]{escape(car.name)}[/bold]: {escape(car.description)}")
    if car.path:
        console.print(f"file: {escape(car.path)}")
    params = car.parameters()
    for section in Car.SECTIONS:
        table = Table(title=escape(f"[{section}]"), title_justify="left")
        table.add_column("parameter")
        table.add_column("value", justify="right")
        table.add_column("unit")
        table.add_column("source", overflow="fold")
        for key, item in params.items():
            if key.split(".", 1)[0] == section:
                table.add_row(key.split(".", 1)[1], f"{item['value']:g}", escape(item["unit"]),
                              escape(item["source"]))
        console.print(table)
    power = perf.get("power_kw", float("nan"))
    table = Table(title=f"Performance (simulated, {power:g} kW qualifying power)", title_justify="left")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for key, label, unit, fmt in _PERFORMANCE_ROWS:
        value = perf.get(key, float("nan"))
        table.add_row(label, fmt.format(value) if math.isfinite(value) else "failed", unit)
    for speed, g in perf.get("lateral_g_by_speed", {}).items():
        table.add_row(f"  steady lateral at {speed} m/s", f"{g:.2f}" if math.isfinite(g) else "failed", "g")
    console.print(table)
