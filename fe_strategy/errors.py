"""Errors of bad input: one clear line, never a traceback.

The library raises typed errors, all subclasses of ``ValueError`` too; the CLI alone turns them into
one line on stderr and exit code 2, wording an ``OptionError`` with the command-line flag it came from.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user (a file, a field, a value).

    The message is one line naming the file, the field, what is wrong and what is allowed.
    The CLI prints it and exits with code 2.
    """

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class SpecError(UserError, ValueError):
    """A study, race, car or track file (or a dict standing for one) that is not valid."""


class ConditionsError(UserError, ValueError):
    """A lap condition outside what it allows (``fe_strategy.ocp.conditions``)."""

    def __init__(self, name: str, value, allowed: str):
        self.name, self.value, self.allowed = name, value, allowed
        super().__init__(f"{name} = {value!r} is not allowed; allowed: {allowed}")


class OptionError(UserError, ValueError):
    """A bad argument to a library function (``workers``, ``mesh_intervals``, ``scheduler``...).

    ``template`` says what is wrong with ``{option}`` standing for the argument: the library's message
    names the argument, and the CLI words the same message with the flag it came from (``--workers``).
    """

    def __init__(self, name: str, template: str):
        self.name, self.template = name, template
        super().__init__(template.replace("{option}", name))

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def worded_for(self, flag: str | None = None) -> str:
        return " ".join(self.template.replace("{option}", flag or self.flag).split())


def where(path, field: str | None = None) -> str:
    """Format 'file: field' for error messages."""
    return f"{path}: {field}" if field else f"{path}"
