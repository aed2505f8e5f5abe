"""README's command table names only commands and options that exist.

Every ``fe-strategy ...`` entry of the table under README's "Command reference" heading is run with
``--help`` (in-process, through the ``cli`` fixture: no solve), and each ``--option`` or ``-o`` named in it
must be an option of that command.  An entry may list several commands: ``track list / info NAME`` is
``track list`` and ``track info``, and a second code span such as ``sweep param NAME ...`` is its own
command.  Command words are lower case; arguments are written in upper case (``NAME``, ``STUDY.toml``).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HEADING = "## Command reference"

COMMAND_WORD = re.compile(r"[a-z][a-z0-9-]*$")
LONG_OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
SHORT_OPTION = re.compile(r"(?<![\w-])-[a-zA-Z](?![\w-])")
# An option row of the help: `│ --out  FILE.h5  ...`, `│ *  --output  -o  DIR ...` (rich) or `  -o, --output`
# (plain click); a wrapped description line is indented much further and is not one.
HELP_ROW = re.compile(r"^[\s│|]{0,8}(?:\*\s{1,3})?((?:--?[A-Za-z][\w-]*)(?:(?:,\s*|\s{1,3})-{1,2}[A-Za-z][\w-]*)*)")


def table_rows(text: str) -> list[str]:
    """The first cell of every body row of the markdown table under the heading."""
    assert HEADING in text, f"README has no {HEADING!r} heading"
    section = text.split(HEADING, 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    assert len(lines) > 2, "no table under the heading"
    rows = []
    for line in lines[2:]:                                   # past the header and the |---| line
        cells = re.split(r"(?<!\\)\|", line)
        rows.append(cells[1].replace("\\|", "|").strip())
    return rows


def root_commands() -> set[str]:
    import typer

    from fe_strategy.cli import _register

    return set(typer.main.get_command(_register()).commands)


def commands_of(cell: str, roots: set[str]) -> list[tuple[tuple[str, ...], list[str]]]:
    """(command path, options named) for each command an entry lists.

    Within one code span, ``A / B`` makes B a sibling of A (``track list / plot NAME`` is ``track plot``);
    a further code span is a command of its own when it starts with ``fe-strategy`` or a top-level command
    (``sweep param ...``), else a sibling of the one before.
    """
    spans = re.findall(r"`([^`]*)`", cell)
    assert spans and spans[0].startswith("fe-strategy "), f"entry does not start with `fe-strategy ...`: {cell}"
    out: list[tuple[tuple[str, ...], list[str]]] = []
    for span in spans:
        for k, piece in enumerate(span.split(" / ")):
            words = piece.split()
            full = bool(words) and words[0] == "fe-strategy"
            if full:
                words = words[1:]
            path = []
            for word in words:
                if not COMMAND_WORD.match(word):
                    break
                path.append(word)
            assert path, f"no command in {piece!r} ({cell})"
            if not full and (k > 0 or path[0] not in roots):
                assert out, f"{piece!r} continues no command ({cell})"
                path = list(out[-1][0][:-1]) + path
            options = LONG_OPTION.findall(piece) + SHORT_OPTION.findall(piece)
            out.append((tuple(path), options))
    return out


def help_options(help_text: str) -> set[str]:
    found: set[str] = set()
    for line in help_text.splitlines():
        row = HELP_ROW.match(line)
        if row:
            found.update(re.findall(r"--?[A-Za-z][\w-]*", row.group(1)))
    return found


def readme_commands():
    roots = root_commands()
    return [entry for cell in table_rows(README.read_text()) for entry in commands_of(cell, roots)]


COMMANDS = readme_commands()


def test_the_table_is_found_and_split_into_its_commands():
    paths = [path for path, _ in COMMANDS]
    assert ("track", "info") in paths and ("track", "plot") in paths and ("car", "info") in paths
    assert ("sweep", "thermal") in paths and ("sweep", "param") in paths and ("solve",) in paths
    assert len(paths) >= 15


def test_the_splitting_of_an_entry():
    roots = {"track", "sweep", "race"}
    assert commands_of("`fe-strategy track list / summary [--plot-dir DIR] / info NAME / plot NAME -o F.png`",
                       roots) == [(("track", "list"), []), (("track", "summary"), ["--plot-dir"]),
                                  (("track", "info"), []), (("track", "plot"), ["-o"])]
    assert commands_of("`fe-strategy sweep thermal S.toml --caps ...` / `sweep param NAME S.toml --values ...`",
                       roots) == [(("sweep", "thermal"), ["--caps"]), (("sweep", "param"), ["--values"])]
    assert commands_of("`fe-strategy race R.toml --from-lap K` / `race R.toml --time-s T`", roots) == [
        (("race",), ["--from-lap"]), (("race",), ["--time-s"])]
    assert commands_of("`fe-strategy track list / plot NAME`", roots | {"plot"}) == [
        (("track", "list"), []), (("track", "plot"), [])]            # a sibling, not the top-level `plot`


@pytest.mark.parametrize(("path", "options"), COMMANDS, ids=[" ".join(path) for path, _ in COMMANDS])
def test_a_readme_command_exists_and_has_the_options_it_names(cli, monkeypatch, path, options):
    monkeypatch.setenv("COLUMNS", "200")                    # one help row per option, nothing folded
    code, out, err = cli(*path, "--help")
    assert code == 0, f"`fe-strategy {' '.join(path)} --help` exited {code}: {err.strip()}"
    known = help_options(out)
    assert "--help" in known, f"no option rows found in the help of {' '.join(path)}:\n{out}"
    missing = [option for option in options if option not in known]
    assert not missing, f"README names {missing} for `fe-strategy {' '.join(path)}`, whose help has {sorted(known)}"


def test_a_misnamed_command_or_option_fails(cli, monkeypatch):
    # The checks above on entries README does not hold: a `show` subcommand of car, an option solve lacks.
    monkeypatch.setenv("COLUMNS", "200")
    (bad_path, _), = commands_of("`fe-strategy car show NAME`", root_commands())
    assert cli(*bad_path, "--help")[0] != 0
    (path, options), = commands_of("`fe-strategy solve STUDY.toml --out F.h5 --wrokers N`", root_commands())
    code, out, _ = cli(*path, "--help")
    assert code == 0 and [o for o in options if o not in help_options(out)] == ["--wrokers"]


def test_the_documents_the_readme_links_exist():
    text = README.read_text()
    targets = set(re.findall(r"\]\(([^)#\s]+)", text)) | set(re.findall(r"(?<![\w/.])(docs/[\w./-]+\.md)", text))
    missing = sorted(t for t in targets if "://" not in t and not (ROOT / t).exists())
    assert not missing, f"README links to files that do not exist: {missing}"
