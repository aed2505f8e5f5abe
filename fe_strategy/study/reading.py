"""Reading the input files (study, calibration and race TOML): the pieces every file format shares.

    class MySpec(StrictModel): ...                     # unknown keys, strings for numbers, nan: errors
    try:
        MySpec.model_validate(data)
    except ValidationError as exc:
        raise validation_error(path, exc, MySpec) from None   # one line: file, field, value, allowed
    given = merge_case_fields(defaults, own)           # [defaults] under a case's own fields
    ref = resolve_ref(spec.track, path.parent)         # a name stays a name; a path is the file's

``fe_strategy.study.spec`` (studies), ``fe_strategy.study.calibration.spec`` (calibrations) and
``fe_strategy.strategy.race_spec`` (races) read their files with these.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from fe_strategy.errors import SpecError, UserError

__all__ = ["StrictModel", "merge_case_fields", "resolve_ref", "validation_error"]


class StrictModel(BaseModel):
    """The base of every file's pydantic models: no unknown keys, no coercion, no nan/inf, read-only.

    Give each field ``json_schema_extra={"allowed": "..."}``: ``validation_error`` quotes it."""

    # strict: "1.5" (a string) or true are not numbers; allow_inf_nan: no silent nan/inf caps.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


def _allowed(model: type[BaseModel], name: str) -> str | None:
    info = model.model_fields.get(name)
    extra = (info.json_schema_extra if info is not None else None) or {}
    return extra.get("allowed") if isinstance(extra, dict) else None


def _model_at(model: type[BaseModel], loc: tuple) -> tuple[type[BaseModel], str]:
    """The model and field a pydantic error location points at (for the 'allowed' text)."""
    current: type[BaseModel] = model
    name = ""
    for part in loc:
        if not isinstance(part, str):
            continue
        info = current.model_fields.get(part)
        if info is None:
            return current, part
        name = part
        ann = info.annotation
        sub = getattr(ann, "__args__", None)
        for cand in (ann, *(sub or ())):
            if isinstance(cand, type) and issubclass(cand, BaseModel):
                current, name = cand, part
                break
    return current, name


def _format_loc(loc: tuple, prefix: str = "") -> str:
    out = prefix
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("float", "int", "str", "literal['race','attack','qualifying']", "function-before"):
            continue  # union branches pydantic adds to the location
        else:
            out += ("." if out else "") + str(part)
    return out


def validation_error(path: Path | str, exc: ValidationError, model: type[BaseModel], where: str = "",
                     loc_start: int = 0) -> UserError:
    """The first error of ``exc`` (validating ``model``) as one SpecError line naming the file, the field,
    the value and what is allowed (the field's ``allowed`` text, or the keys allowed where one is unknown).

    ``where`` replaces the first ``loc_start`` parts of the error location (e.g. ``cases[1] (id 'ref2')``).
    """
    err = exc.errors()[0]
    loc = tuple(err["loc"])
    rest = _format_loc(loc[loc_start:])
    if where and rest:
        # "cases[2] (id 'x'): soc0", but "cases[2].id" and "grid.soc0[1]" without a label.
        where = f"{where}: {rest}" if where.endswith(")") else f"{where}.{rest}"
    else:
        where = where or rest
    sub_model, name = _model_at(model, loc)
    if err["type"] == "extra_forbidden":
        known = ", ".join(k for k in sub_model.model_fields)
        return SpecError(f"{path}: {where}: unknown key; allowed keys here: {known}")
    if err["type"] == "missing":
        allowed = _allowed(sub_model, name)
        return SpecError(f"{path}: {where}: required but missing" + (f"; give {allowed}" if allowed else ""))
    msg = str(err["msg"]).removeprefix("Value error, ")
    msg = msg[:1].lower() + msg[1:]
    value = err.get("input")
    shown = f" = {value!r}" if not isinstance(value, dict | list) else ""
    allowed = _allowed(sub_model, name)
    return SpecError(f"{path}: {where}{shown}: {msg}" + (f"; allowed: {allowed}" if allowed else ""))


def merge_case_fields(defaults: dict[str, Any], own: dict[str, Any]) -> dict[str, Any]:
    """A case's fields: ``defaults`` (its file's [defaults]) with its ``own`` on top.

    power_mode and power_limit_kw are one choice: a case giving either drops both from the defaults."""
    merged = dict(defaults)
    if "power_mode" in own or "power_limit_kw" in own:
        merged.pop("power_mode", None)
        merged.pop("power_limit_kw", None)
    merged.update(own)
    return merged


def resolve_ref(value: str, base: Path | None) -> str:
    """A file's ``track`` or ``car`` as the loaders take it: a shipped name stays a name; a path (one with a
    separator or a suffix) relative to ``base`` (the file's folder) when it is there, resolved when it exists."""
    p = Path(value).expanduser()
    looks_like_path = "/" in value or "\\" in value or p.suffix != ""
    if not looks_like_path:
        return value
    if not p.is_absolute() and base is not None and (base / p).exists():
        p = base / p
    return str(p.resolve()) if p.exists() else str(p)
