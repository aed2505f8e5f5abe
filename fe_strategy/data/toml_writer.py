"""A small TOML writer for the files fe-strategy writes itself (fitted car files, calibrated sidecars).

``dumps(doc)`` handles what those files hold: text, numbers, booleans, lists of them, tables, arrays of
tables, and *inline* tables for a table inside a table whose values are all plain (a car parameter's
``{ value = ..., source = "..." }``).  Floats are written with ``repr``, so they read back exactly.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(name: str) -> str:
    return name if _BARE_KEY.match(name) else json.dumps(name, ensure_ascii=False)


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        # A JSON string is a valid TOML basic string (the same escapes, \uXXXX for control characters).
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_scalar(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _plain(value: Any) -> bool:
    """A value written on its key's line (not as a table or an array of tables)."""
    if isinstance(value, dict):
        return all(_plain(v) and not isinstance(v, dict) for v in value.values())
    if isinstance(value, list | tuple):
        return not any(isinstance(v, dict) for v in value)
    return True


def _table(path: list[str], doc: dict, lines: list[str], top: bool) -> None:
    plain = {k: v for k, v in doc.items() if (_plain(v) and not (top and isinstance(v, dict)))}
    for k, v in plain.items():
        lines.append(f"{_key(k)} = {_scalar(v)}")
    for k, v in doc.items():
        if k in plain:
            continue
        sub = [*path, _key(k)]
        if isinstance(v, dict):
            if not v or any(_plain(x) for x in v.values()):  # a table of tables alone needs no header of its own
                lines += ["", f"[{'.'.join(sub)}]"]
            _table(sub, v, lines, top=False)
        else:
            for item in v:
                lines += ["", f"[[{'.'.join(sub)}]]"]
                _table(sub, item, lines, top=False)


def dumps(doc: dict, header: str = "") -> str:
    """The TOML text of ``doc``; ``header`` (lines of text) goes first as comments."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()] if header else []
    _table([], doc, lines, top=True)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename: a crash or
    Ctrl-C leaves the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
