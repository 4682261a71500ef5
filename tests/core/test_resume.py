"""Durable runs: a run killed with SIGKILL and resumed loses nothing and ends with the uninterrupted record."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from multipoint.record.store import JsonLines, read_jsonl

CONFIG = {
    "bax": {
        "seed": 3,
        "n_initial": 6,
        "n_samples": 8,
        "n_features": 256,
        "acquisition": {"n_candidates": 128, "n_starts": 2, "steps": 5},
    }
}
N = 16
KEYS = ("step", "point", "values", "reason", "model_state")


def multipoint(*args, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "multipoint.cli.main", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def essential(run_dir: Path) -> list[dict]:
    return [{k: r.get(k) for k in KEYS} for r in read_jsonl(run_dir / "measurements.jsonl")]


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_record(tmp_path):
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(CONFIG))
    full, killed = tmp_path / "full", tmp_path / "killed"
    p = multipoint("run", "toy-parabola", "-n", str(N), "--out", str(full), "--config", str(cfg), "--quiet")
    assert p.wait(timeout=600) == 0, p.stderr.read()

    p = multipoint("run", "toy-parabola", "-n", str(N), "--out", str(killed), "--config", str(cfg), "--quiet")
    log = killed / "measurements.jsonl"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 9):
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)  # mid-run, after at least 9 model-based... and initial measurements
    p.wait(timeout=60)
    before = essential(killed)
    assert 9 <= len(before) < N, len(before)

    r = multipoint("resume", str(killed), "--quiet")
    out, err = r.communicate(timeout=600)
    assert r.returncode == 0, err
    after = essential(killed)
    assert after[: len(before)] == before  # nothing measured was lost or rewritten
    assert after == essential(full)  # and the resumed run measured exactly what the uninterrupted one did
    assert [r["step"] for r in after] == list(range(N))
    # the recommendations average the minimisers of earlier estimates: the resumed run took over the recorded
    # ones, so it recommends what the uninterrupted run did (the last row per step: a step may be re-estimated)
    recommended = [
        {r["step"]: (r["controls"], r["n_effective"]) for r in read_jsonl(d / "estimates.jsonl")}
        for d in (full, killed)
    ]
    assert recommended[0].keys() == recommended[1].keys() and max(v[1] for v in recommended[0].values()) > 1
    for step, (controls, n_effective) in recommended[0].items():
        assert recommended[1][step][1] == pytest.approx(n_effective, rel=1e-12), step
        assert recommended[1][step][0] == pytest.approx(controls, rel=0, abs=1e-12), step


def test_a_torn_last_line_is_dropped_before_appending(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"step": 0}\n{"step": 1, "poi')  # a crash mid-write
    assert read_jsonl(path) == [{"step": 0}]
    log = JsonLines(path)
    log.append({"step": 1})
    log.close()
    assert read_jsonl(path) == [{"step": 0}, {"step": 1}]


def test_resume_refuses_a_directory_without_a_run(tmp_path):
    r = multipoint("resume", str(tmp_path))
    _, err = r.communicate(timeout=300)
    assert r.returncode == 2 and "is not a run directory (no run.json)" in err


# -- a damaged record is refused, naming the file, the line and the field; never a silent drop or duplicate --

SMALL = {
    "bax": {
        "seed": 2,
        "n_initial": 3,
        "n_samples": 4,
        "n_features": 128,
        "model": {"fit_maxiter": 20},
        "acquisition": {"n_candidates": 64, "n_starts": 2, "steps": 2},
    }
}
FILES = ("run.json", "measurements.jsonl", "steps.jsonl", "estimates.jsonl")


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    """A finished toy-parabola run of 5 measurements (x1, x2 in [-1, 1]; observable y)."""
    from multipoint.cli.main import main

    base = tmp_path_factory.mktemp("record")
    cfg = base / "config.json"
    cfg.write_text(json.dumps(SMALL))
    assert main(["run", "toy-parabola", "-n", "5", "--out", str(base / "run"), "--config", str(cfg), "--quiet"]) in (
        0,
        3,
    )
    return base / "run"


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _edit_line(path: Path, index: int, edit) -> None:
    lines = _lines(path)
    row = json.loads(lines[index])
    edit(row)
    lines[index] = json.dumps(row) + "\n"
    path.write_text("".join(lines))


def _older_format(run: Path) -> None:
    """The record as written before lines carried checksums (record_format 1): what only the checks of the fields
    themselves can judge."""
    meta = json.loads((run / "run.json").read_text())
    del meta["record_format"]
    (run / "run.json").write_text(json.dumps(meta))
    for name in FILES[1:]:
        rows = [json.loads(x) for x in _lines(run / name)]
        (run / name).write_text("".join(json.dumps({k: v for k, v in r.items() if k != "crc"}) + "\n" for r in rows))


def _set(path, value):
    def edit(row):
        keys = path.split(".")
        target = row
        for k in keys[:-1]:
            target = target[k]
        if value is KeyError:
            del target[keys[-1]]
        else:
            target[keys[-1]] = value

    return edit


DAMAGE = {
    "a corrupt middle line": (
        False,
        lambda run: (run / "measurements.jsonl").write_text(
            "".join(x if i != 2 else '{"step": 2, "poi\n' for i, x in enumerate(_lines(run / "measurements.jsonl")))
        ),
        "measurements.jsonl, line 3: not valid JSON",
    ),
    "a truncated run.json": (
        False,
        lambda run: (run / "run.json").write_text((run / "run.json").read_text()[:200]),
        "run.json, line",
    ),
    "run.json without its configuration": (
        False,
        lambda run: (run / "run.json").write_text(
            json.dumps({k: v for k, v in json.loads((run / "run.json").read_text()).items() if k != "config"})
        ),
        "run.json: field config is missing",
    ),
    "a point outside the domain": (
        False,
        lambda run: _edit_line(run / "measurements.jsonl", 1, _set("point.x1", 5.0)),
        "measurements.jsonl, line 2: field 'point': {\"x1\": 5.0",
    ),
    "a changed value (y = -1)": (
        False,
        lambda run: _edit_line(run / "measurements.jsonl", 3, _set("values.y", -1.0)),
        "measurements.jsonl, line 4: field 'values': {",
    ),
    "a line without its checksums": (
        False,
        lambda run: _edit_line(run / "measurements.jsonl", 1, _set("crc", KeyError)),
        "measurements.jsonl, line 2: field crc is missing",
    ),
    "an older record: a point outside the domain": (
        True,
        lambda run: _edit_line(run / "measurements.jsonl", 1, _set("point.x1", 5.0)),
        "measurements.jsonl, line 2: field point.x1: 5.0, expected a number within [-1.0, 1.0]",
    ),
    "an older record: a non-numeric point": (
        True,
        lambda run: _edit_line(run / "measurements.jsonl", 2, _set("point.x2", "abc")),
        'measurements.jsonl, line 3: field point.x2: "abc", expected a number',
    ),
    "an older record: a missing key": (
        True,
        lambda run: _edit_line(run / "measurements.jsonl", 1, _set("values", KeyError)),
        "measurements.jsonl, line 2: field values is missing",
    ),
    "a line recorded twice": (
        False,
        lambda run: (run / "measurements.jsonl").write_text(
            "".join(_lines(run / "measurements.jsonl") + _lines(run / "measurements.jsonl")[2:3])
        ),
        "measurements.jsonl, line 6: field step: 2, expected 5",
    ),
    "a line lost": (
        False,
        lambda run: (run / "measurements.jsonl").write_text(
            "".join(x for i, x in enumerate(_lines(run / "measurements.jsonl")) if i != 1)
        ),
        "measurements.jsonl, line 2: field step: 2, expected 1",
    ),
    "an empty measurements.jsonl after steps": (
        False,
        lambda run: (run / "measurements.jsonl").write_text(""),
        "steps.jsonl, line 1: field step: 0, expected at most -1",
    ),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_resume_refuses_a_damaged_record_naming_file_line_and_field_and_changes_nothing(record, tmp_path, capsys, case):
    from multipoint.cli.main import main

    older, damage, named = DAMAGE[case]
    run = tmp_path / "run"
    shutil.copytree(record, run)
    if older:
        _older_format(run)
    damage(run)
    before = {name: (run / name).read_bytes() for name in FILES}
    assert main(["resume", str(run), "--measurements", "7", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert named in err, err
    assert str(run) in err and "nothing was resumed or changed" in err
    if case.startswith("a changed value"):
        assert '"y": -1.0} does not match its checksum: changed after it was written' in err
    assert {name: (run / name).read_bytes() for name in FILES} == before
    if case != "a truncated run.json" and not case.startswith("run.json"):
        assert main(["report", str(run), "--out", str(tmp_path / "rep")]) == 2  # the report refuses it too


def test_a_torn_last_line_is_the_one_repair_and_the_resume_neither_loses_nor_duplicates(record, tmp_path, capsys):
    from multipoint.cli.main import main

    run = tmp_path / "run"
    shutil.copytree(record, run)
    kept = read_jsonl(run / "measurements.jsonl")
    with open(run / "measurements.jsonl", "a") as fh:
        fh.write('{"step": 5, "point": {"x1": 0.1')  # a crash while writing the sixth line
    assert main(["resume", str(run), "--measurements", "7", "--quiet"]) in (0, 3)
    assert "measurements.jsonl, line 6: torn by a crash while it was written" in capsys.readouterr().err
    after = read_jsonl(run / "measurements.jsonl", checksums=True)
    assert after[:5] == kept and [r["step"] for r in after] == list(range(7))
    assert [r["step"] for r in read_jsonl(run / "steps.jsonl")] == list(range(7))


def test_a_complete_last_line_without_its_newline_is_kept(tmp_path):
    path = tmp_path / "log.jsonl"
    log = JsonLines(path)
    log.append({"step": 0})
    log.append({"step": 1})
    log.close()
    path.write_bytes(path.read_bytes()[:-1])  # only the newline was lost
    JsonLines(path).close()
    assert read_jsonl(path, checksums=True) == [{"step": 0}, {"step": 1}]


def test_an_empty_record_of_a_run_that_died_before_measuring_starts_from_the_first(record, tmp_path, capsys):
    from multipoint.cli.main import main

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(record / "run.json", run / "run.json")
    (run / "measurements.jsonl").write_text("")
    assert main(["resume", str(run), "--measurements", "2", "--quiet"]) == 3  # no estimate after 2: a warning
    assert "note: no measurement recorded yet: the run starts from its first" in capsys.readouterr().err
    assert [r["step"] for r in read_jsonl(run / "measurements.jsonl")] == [0, 1]
