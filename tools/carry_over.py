"""Carry named fields of one car file into another: the paper's Gen3 takes the Gen2's fitted values.

    python tools/carry_over.py FROM.toml TO.toml --reason "P: sec. 4.4 ..." section.field [section.field ...]

Each named line of TO is rewritten with FROM's value and the source "<reason> (<FROM's source>)"; every other
line (comments, order, other fields) stays as it is.  Used after paper_energy_heat.toml to give gen3-paper
the Gen2's battery, cooling and brake bias (docs/reproduction.md, "The calibration chain").
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from pathlib import Path

SECTION_RE = re.compile(r"^\[(\w+)\]")
FIELD_RE = re.compile(r"^(\w+) = \{")


def carry_over(source: Path, target: Path, fields: list[str], reason: str) -> list[str]:
    """Rewrite ``fields`` ("section.field") of ``target`` with ``source``'s values; returns the new lines."""
    values = tomllib.loads(source.read_text())
    wanted = set(fields)
    section, out = None, []
    for line in target.read_text().splitlines():
        if m := SECTION_RE.match(line):
            section = m.group(1)
        if (m := FIELD_RE.match(line)) and f"{section}.{m.group(1)}" in wanted:
            entry = values[section][m.group(1)]
            note = str(entry["source"]).replace('"', "'")
            line = f'{m.group(1)} = {{ value = {float(entry["value"])!r}, source = "{reason} ({note})" }}'
            wanted.discard(f"{section}.{m.group(1)}")
        out.append(line)
    if wanted:
        raise SystemExit(f"{target}: no field {', '.join(sorted(wanted))}; give section.field names of that file")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path)
    parser.add_argument("target", type=Path)
    parser.add_argument("fields", nargs="+", help="section.field, e.g. battery.resistance_scale")
    parser.add_argument("--reason", required=True, help="why the value carries over (the new source's start)")
    args = parser.parse_args(argv)
    lines = carry_over(args.source, args.target, args.fields, args.reason)
    args.target.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
