"""The paper's printed numbers, from ``paper_values.toml`` beside this module.

    printed("table5.ref1_lap_time")        # the number (a float; a tuple for a curve's coefficients)
    paper_value("table5.ref1_lap_time")    # PaperValue(value, "s", "Table 5, Ref 1 (200 kW): lap time")

Keys are ``<table>.<name>`` of the file.  A key that is not in the file is a KeyError naming it.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from importlib import resources

VALUES_FILE = "paper_values.toml"


@dataclass(frozen=True)
class PaperValue:
    """One number (or one curve's coefficients) as the paper prints it."""

    value: float | tuple[float, ...]
    unit: str
    where: str                      # its place in the paper


@cache
def paper_values() -> dict[str, PaperValue]:
    """Every value of the file by its dotted key."""
    text = resources.files("fe_strategy.report").joinpath(VALUES_FILE).read_text(encoding="utf-8")
    out = {}
    for table, entries in tomllib.loads(text).items():
        for name, entry in entries.items():
            value = entry["value"]
            value = tuple(float(v) for v in value) if isinstance(value, list) else float(value)
            out[f"{table}.{name}"] = PaperValue(value, str(entry["unit"]), str(entry["where"]))
    return out


def paper_value(key: str) -> PaperValue:
    try:
        return paper_values()[key]
    except KeyError:
        raise KeyError(f"{key!r} is not in {VALUES_FILE}") from None


def printed(key: str):
    """The number (or the coefficients) the paper prints at ``key``."""
    return paper_value(key).value
