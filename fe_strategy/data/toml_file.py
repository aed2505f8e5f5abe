"""Reading a user's file (a study, a race, a calibration TOML; a circuit's data, a logged lap): one clear line for
every way it can fail."""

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


def read_text_file(path: Path, encoding: str = "utf-8", hint: str = "") -> str:
    """The text of a user's data file; a missing file, an unreadable one or one that is not text in
    ``encoding`` raises a UserError with one line naming the file (``hint``: what to give instead)."""
    if not path.is_file():
        raise UserError(f"{path}: file not found")
    try:
        return path.read_text(encoding=encoding)
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file (cannot decode as UTF-8)" + (f"; {hint}" if hint else "")) from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read the file ({exc.strerror})") from None
