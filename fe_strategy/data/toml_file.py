"""Reading a user's TOML file (a study, a race, a calibration): one clear line for every way it can fail."""

from __future__ import annotations

import tomllib
from pathlib import Path

from fe_strategy.errors import UserError


def read_toml_file(path: str | Path, kind: str, error: type[UserError] = UserError) -> dict:
    """The document of the ``kind`` file at ``path`` ("study", "race", ...); a missing file, a folder, an
    unreadable file or bad TOML raises ``error`` with one line naming the file."""
    path = Path(path)
    if not path.exists():
        raise error(f"{path}: {kind} file not found")
    if path.is_dir():
        raise error(f"{path}: is a directory; give a {kind} .toml file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
