"""`fe-strategy track ...` through the CLI entry point: outputs, and one clear line for bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from fe_strategy.cli import main

SUMMARY_KEYS = {"length_m", "total_turning_rad", "min_radius_m", "corners", "width_min_m", "width_mean_m",
                "width_max_m", "smoothing_max_dev_m", "smoothing_rms_dev_m", "n_points"}


def run(capsys, *argv):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def circle_rows(n=60, r=50.0):
    th = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return [(r * math.cos(a), r * math.sin(a)) for a in th]


def csv_text(rows, header="# x_m,y_m,w_tr_right_m,w_tr_left_m", widths=("5.0", "5.0")):
    body = "\n".join(f"{x:.4f},{y:.4f},{widths[0]},{widths[1]}" for x, y in rows)
    return f"{header}\n{body}\n"


def test_info_json_has_exactly_the_keys(capsys):
    code, out, err = run(capsys, "track", "info", "marrakesh", "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert set(summary) == SUMMARY_KEYS
    assert abs(summary["length_m"] - 2971.0) / 2971.0 < 0.015
    assert summary["total_turning_rad"] == pytest.approx(2 * math.pi, abs=0.01)
    assert isinstance(summary["corners"], int) and isinstance(summary["n_points"], int)


def test_info_table_list_and_width_override(capsys):
    code, out, _ = run(capsys, "track", "info", "berlin_2018")
    assert code == 0 and "smoothing_max_dev_m" in out and "corners" in out
    code, out, _ = run(capsys, "track", "list")
    assert code == 0
    for name in ("marrakesh", "berlin_2018", "norisring", "test_circuit"):
        assert name in out
    code, out, _ = run(capsys, "track", "info", "marrakesh", "--json", "--width-m", "10")
    assert code == 0
    assert json.loads(out)["width_mean_m"] == pytest.approx(10.0)


def test_plot_writes_png(capsys, tmp_path):
    target = tmp_path / "figs" / "test_circuit.png"
    code, out, err = run(capsys, "track", "plot", "test_circuit", "-o", str(target))
    assert code == 0, err
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _bad(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


BAD_INPUTS = {
    "missing column": (lambda d: _bad(d, "a.csv", csv_text(circle_rows(), header="# x_m,y_m,w_tr_right_m")),
                       "missing column 'w_tr_left_m'"),
    "NaN": (lambda d: _bad(d, "b.csv", csv_text(circle_rows()).replace("50.0000,0.0000", "nan,0.0000")),
            "not a finite number"),
    "too few points": (lambda d: _bad(d, "c.csv", csv_text(circle_rows(n=9))), "need at least 10"),
    "negative width": (lambda d: _bad(d, "d.csv", csv_text(circle_rows(), widths=("-1.0", "5.0"))),
                       "widths must be > 0"),
    "zero width": (lambda d: _bad(d, "e.csv", csv_text(circle_rows(), widths=("5.0", "0"))),
                   "widths must be > 0"),
    "open trace": (lambda d: _bad(d, "f.csv", csv_text(circle_rows(n=120)[:90])), "the trace is open"),
    "self-intersecting": (lambda d: _bad(d, "g.csv", csv_text(  # a figure eight
        [(100 * math.sin(a), 50 * math.sin(2 * a)) for a in np.linspace(0, 2 * math.pi, 200, endpoint=False)]
    )), "crosses itself"),
    "unreadable JSON": (lambda d: _bad(d, "h.json", '{"pts": [1, 2'), "not valid JSON"),
    "unknown JSON layout": (lambda d: _bad(d, "i.json", '{"points": []}'), "unknown JSON layout"),
    "unknown format": (lambda d: _bad(d, "j.xlsx", "x"), "unknown file format"),
    "not a number": (lambda d: _bad(d, "k.csv", csv_text(circle_rows()).replace("50.0000,0", "abc,0")),
                     "is not a number"),
    "GPS without width": (lambda d: _bad(d, "l.geojson", json.dumps({"type": "LineString", "coordinates": [
        [11.5 + 0.001 * math.cos(a), 48.1 + 0.0007 * math.sin(a)] for a in np.linspace(0, 6.2, 40)]})),
        "has no track widths"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_gives_one_clear_line(capsys, tmp_path, case):
    make, expected = BAD_INPUTS[case]
    path = make(tmp_path)
    code, out, err = run(capsys, "track", "info", path)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and expected in lines[0]
    assert "Traceback" not in err + out
    assert path.split("/")[-1] in lines[0]  # names the file


def test_unknown_name_lists_the_known_ones(capsys):
    code, _, err = run(capsys, "track", "info", "monza")
    assert code == 2
    assert err.count("\n") == 1 and "unknown circuit 'monza'" in err and "marrakesh" in err


def test_bad_width_option(capsys):
    code, _, err = run(capsys, "track", "info", "marrakesh", "--width-m", "-3")
    assert code == 2 and err.count("\n") == 1 and "--width-m" in err


def test_console_script_exit_code_and_no_traceback(tmp_path):
    # The real entry point, in a fresh interpreter (what a user runs).
    bad = tmp_path / "open.csv"
    bad.write_text(csv_text(circle_rows(n=120)[:90]))
    res = subprocess.run([sys.executable, "-c", "from fe_strategy.cli import main; main()", "track", "info",
                          str(bad)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and res.stderr.startswith("error: ")
    assert "Traceback" not in res.stderr


def test_a_stray_toml_beside_the_data_is_skipped_even_if_not_utf8(capsys, tmp_path):
    """Only <stem>.toml, or a TOML whose 'data' names the file, is a data file's sidecar: a study, another
    file's sidecar or a file that is not even UTF-8 in the same folder is not read as one."""
    data = tmp_path / "loop.csv"
    data.write_text(csv_text(circle_rows()))
    (tmp_path / "notes.toml").write_bytes(b'name = "caf\xe9"\n')  # Latin-1, not UTF-8
    (tmp_path / "other.toml").write_text('data = "elsewhere.csv"\n')  # another file's (broken) sidecar
    code, out, err = run(capsys, "track", "info", str(data), "--json")
    assert code == 0, err
    assert err == "" and json.loads(out)["length_m"] == pytest.approx(2 * math.pi * 50.0, rel=2e-3)
    # A TOML under another name whose 'data' names the file is its sidecar: its width is used.
    (tmp_path / "meta.toml").write_text('data = "loop.csv"\nsource = "test"\nlicence = "CC0"\n'
                                        '[width]\ntotal_m = 7.0\nreason = "test"\n')
    data.write_text("# x_m,y_m\n" + "".join(f"{x:.4f},{y:.4f}\n" for x, y in circle_rows()))  # no widths
    code, out, err = run(capsys, "track", "info", str(data), "--json")
    assert code == 0, err
    assert json.loads(out)["width_mean_m"] == pytest.approx(7.0)


def test_the_files_own_sidecar_not_utf8_is_one_line_and_exit_2(capsys, tmp_path):
    data = tmp_path / "loop.csv"
    data.write_text(csv_text(circle_rows()))
    (tmp_path / "loop.toml").write_bytes(b'data = "loop.csv"\nsource = "caf\xe9"\nlicence = "CC0"\n')
    code, out, err = run(capsys, "track", "info", str(data))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err + out, err
    assert lines[0].startswith(f"error: {tmp_path / 'loop.toml'}: ") and "UTF-8" in lines[0]
    # The same through the console script, in a fresh interpreter.
    res = subprocess.run([sys.executable, "-c", "from fe_strategy.cli import main; main()", "track", "info",
                          str(data)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.strip() == lines[0] and "Traceback" not in res.stderr
