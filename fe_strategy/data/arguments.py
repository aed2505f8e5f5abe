"""A track or car argument of the Python API: the object itself, a shipped name, or a path.

    as_track("marrakesh")        # load_track("marrakesh"); a Track passes through unchanged
    as_car(Path("my_car.toml"))  # load_car(...); a Car passes through unchanged

The names and paths resolve with ``load_track`` / ``load_car``, as a study file's ``track`` and ``car``
do; anything else (another type, an unknown name, a file that does not load) is one ``OptionError``
naming the argument and saying what it takes.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fe_strategy.data.cars import Car, load_car, shipped_cars
from fe_strategy.data.track import Track, load_track, shipped_tracks
from fe_strategy.errors import OptionError, UserError

__all__ = ["as_car", "as_track"]


def as_track(value: Track | str | Path, name: str = "track") -> Track:
    """The Track ``value`` is, or names (a shipped circuit) or points to (a track file); ``name``: the argument."""
    return _as(value, name, Track, load_track, shipped_tracks, "circuit", "track list", "track file",
               "fe.load_track")


def as_car(value: Car | str | Path, name: str = "car") -> Car:
    """The Car ``value`` is, or names (a shipped car) or points to (a car .toml); ``name``: the argument."""
    return _as(value, name, Car, load_car, shipped_cars, "car", "car list", "car .toml file", "fe.load_car")


def _as(value: Any, name: str, kind: type, load: Callable[[Any], Any], shipped: Callable[[], list[str]],
        noun: str, list_command: str, file_noun: str, loader_name: str) -> Any:
    if isinstance(value, kind):
        return value
    if isinstance(value, bool) or not isinstance(value, str | Path):
        raise OptionError(name, f"{{option}}: {_shown(value)} is not a {kind.__name__.lower()}; give a shipped "
                          f"{noun} name (fe-strategy {list_command}), a path to a {file_noun} or a "
                          f"{kind.__name__} ({loader_name})")
    try:
        return load(value)
    except UserError as exc:
        text = str(value)
        looks_like_name = isinstance(value, str) and "/" not in text and "\\" not in text and Path(text).suffix == ""
        if not (looks_like_name and text not in shipped()):
            raise OptionError(name, f"{{option}}: {exc}") from None   # a file that is missing or does not load
        close = difflib.get_close_matches(text, shipped(), n=1)
        hint = f"did you mean {close[0]!r}?" if close else f"shipped: {', '.join(shipped())}"
        raise OptionError(name, f"{{option}}: {text!r} is not a shipped {noun} (fe-strategy {list_command}) or "
                          f"a {file_noun}; {hint}") from None


def _shown(value: Any) -> str:
    """The wrong value in a message: its type, and its name or a short repr."""
    if value is None or isinstance(value, bool | int | float):
        return repr(value)
    label = getattr(value, "name", None)
    if isinstance(label, str):
        return f"a {type(value).__name__} ({label!r})"
    text = repr(value)
    return f"a {type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"
