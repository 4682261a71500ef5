"""One record format: a run recorded from Python is the run the command line records, line for line; both are
reported and resumed alike, from the command line and from Python; records of earlier formats still read.

The oracle of a Python run is the command line's run at the same seed: every field of every line is compared,
except the wall times.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

import multipoint
from multipoint.cli.main import main
from multipoint.contract.registry import make_problem
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.optimiser.diagnostics import Diagnostics
from multipoint.optimiser.resuming import ProblemMismatchError
from multipoint.record.record_format import LINE_FILES, RECORD_FORMAT, RunHeader
from multipoint.record.store import RecordError, RunRecord, read_jsonl, read_record

RECORDS = Path(__file__).parent / "records"  # written by the code of record format 2 (see its README)
BAX = dict(
    seed=1,
    n_initial=4,
    n_samples=8,
    n_features=128,
    model={"fit_maxiter": 30},
    acquisition={"n_candidates": 64, "n_starts": 2, "steps": 2},
)
OPTIONS = dict(scan_points=7, seed=0)
WALL = {"time", "measure_seconds", "timings", "seconds", "created"}  # when and how long: differ run to run
N = 6


def content(run_dir: Path) -> dict:
    """Every file of a record but the wall times: ``run.json`` and each JSON-lines file's lines, in order."""
    out = {"run.json": {k: v for k, v in json.loads((run_dir / "run.json").read_text()).items() if k not in WALL}}
    for name in LINE_FILES:
        if name != "exits.jsonl":  # a process's exit: only the command line has one
            out[name] = [{k: v for k, v in r.items() if k not in WALL} for r in read_jsonl(run_dir / name)]
    return out


def assert_same_record(got: Path, expected: Path) -> None:
    a, b = content(got), content(expected)
    assert a.keys() == b.keys()
    for name in a:
        assert a[name] == b[name], name


def cli_run(out: Path, tmp_path: Path, n: int = N, *extra: str) -> int:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"bax": BAX, "problem": OPTIONS}))
    return main(["run", "toy-parabola", "-n", str(n), "--config", str(cfg), "--out", str(out), "--quiet", *extra])


def python_run(out: Path, n: int = N, problem=None, **record) -> None:
    """The run as docs/getting-started.md records it from Python."""
    problem = problem if problem is not None else make_problem("toy-parabola", **OPTIONS)
    bax = MultipointBAX.for_problem(problem, BAXConfig(**BAX))
    bax.run(problem, n, sinks=[RunRecord(out, **record), Diagnostics(bax, problem, run_dir=out)])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same run from the command line and from Python, each also reported and resumed by the command line."""
    base = tmp_path_factory.mktemp("runs")
    assert cli_run(base / "cli", base) == 0
    python_run(base / "python")
    return base


def test_a_run_recorded_from_python_is_the_command_lines_run(runs):
    assert_same_record(runs / "python", runs / "cli")
    header = json.loads((runs / "python" / "run.json").read_text())
    assert header["record_format"] == RECORD_FORMAT and header["problem_name"] == "toy-parabola"
    assert header["problem_options"] == {"n_controls": 2, "noise_std": 0.02, **OPTIONS}  # every option, defaults too
    assert header["n_measurements"] == N and header["known_optimum"]["value"] == pytest.approx(0.1**0.5)


def test_report_and_resume_of_a_python_run_are_the_command_lines(runs, tmp_path, capsys):
    for name in ("cli", "python"):
        assert main(["report", str(runs / name), "--out", str(tmp_path / f"report-{name}")]) == 0
    summaries = [
        _without_timings((tmp_path / f"report-{name}" / "summary.md").read_text(), runs / name)
        for name in ("cli", "python")
    ]
    assert summaries[0] == summaries[1] and "# Run report: toy-parabola" in summaries[0]
    resumed = {}
    for name in ("cli", "python"):
        resumed[name] = tmp_path / f"resumed-{name}"
        shutil.copytree(runs / name, resumed[name])
        assert main(["resume", str(resumed[name]), "-n", str(N + 2), "--quiet"]) == 0
        assert [r["step"] for r in read_jsonl(resumed[name] / "measurements.jsonl")] == list(range(N + 2))
    capsys.readouterr()
    assert_same_record(resumed["python"], resumed["cli"])


def _without_timings(summary: str, run_dir: Path) -> str:
    """A report's summary without its section of step times and with its run directory as ``RUN_DIR``."""
    sections = summary.replace(str(run_dir), "RUN_DIR").split("\n## ")
    return "\n## ".join(s for s in sections if not s.startswith("Time\n"))


def test_every_line_holds_every_field_of_its_type_and_nothing_else(runs):
    recorded = read_record(runs / "python")
    assert recorded.header.model_extra == {} and list(recorded.header.fields()) == list(RunHeader.model_fields)
    assert json.loads((runs / "python" / "run.json").read_text()) == recorded.header.fields()
    for name, model in LINE_FILES.items():
        rows = read_jsonl(runs / "cli" / name)
        assert rows or name in ("stops.jsonl", "verification.jsonl"), name
        for line, row in zip(recorded.lines[name], rows):
            assert line.model_extra == {} and list(row) == list(model.model_fields), name


# -- resume from Python ------------------------------------------------------------------------------------

KILL = """
import os, sys
from multipoint.cli.main import main
from multipoint.record.store import RunRecord

def on_step(self, report, _on_step=RunRecord.on_step):
    _on_step(self, report)
    if report.step == {k} - 1:
        os._exit(9)  # as SIGKILL: no clean-up, no stop line, the other sinks not told

RunRecord.on_step = on_step
sys.exit(main(sys.argv[1:]))
"""


def test_resume_from_python_continues_a_killed_run_exactly_as_the_command_line(tmp_path, capsys):
    """A command-line run killed after its 4th measurement (a deterministic kill: the process exits without any
    clean-up right after the measurement's line), resumed once by ``multipoint resume`` and once by
    ``multipoint.resume``: the same record, and the uninterrupted run's measurements."""
    assert cli_run(tmp_path / "full", tmp_path, N + 1) == 0
    cfg = tmp_path / "cfg.json"
    killed = tmp_path / "killed"
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            KILL.format(k=4),
            "run",
            "toy-parabola",
            "-n",
            str(N + 1),
            "--config",
            str(cfg),
            "--out",
            str(killed),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=600,
    )
    assert proc.returncode == 9, proc.stderr
    assert len(read_jsonl(killed / "measurements.jsonl")) == 4 and not (killed / "exits.jsonl").exists()
    shutil.copytree(killed, tmp_path / "by-cli")
    assert main(["resume", str(tmp_path / "by-cli"), "--quiet"]) == 0
    capsys.readouterr()
    shutil.copytree(killed, tmp_path / "by-python")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about: the toy draws its noise from the context
        result = multipoint.resume(tmp_path / "by-python")
    assert_same_record(tmp_path / "by-python", tmp_path / "by-cli")
    measured = [content(d)["measurements.jsonl"] for d in (tmp_path / "by-python", tmp_path / "full")]
    assert measured[0] == measured[1]  # the killed and resumed run measured what the uninterrupted one did
    final = content(tmp_path / "full")["estimates.jsonl"][-1]
    assert final["final"] and result.estimate.controls.tolist() == list(final["controls"].values())
    assert result.X.shape == (N + 1, 3) and len(read_jsonl(tmp_path / "by-python" / "stops.jsonl")) == 0


def test_a_problem_not_built_by_the_registry_is_reported_and_resumed_from_python_only(tmp_path, capsys):
    from multipoint_toys.parabola import ToyParabola

    run = tmp_path / "run"
    python_run(run, 4, problem=ToyParabola(**OPTIONS))
    header = json.loads((run / "run.json").read_text())
    assert header["problem_name"] is None and header["problem_options"] is None
    assert main(["report", str(run), "--out", str(tmp_path / "rep")]) == 0
    assert "# Run report: toy-parabola" in (tmp_path / "rep" / "summary.md").read_text()
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert main(["resume", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{run / 'run.json'}: field problem_name: null" in err and "not built by multipoint.contract.registry" in err
    assert f"multipoint.resume({str(run)!r}, problem=...)" in err
    with pytest.raises(ProblemMismatchError, match=r"field problem_name: null.*problem=\.\.\."):
        multipoint.resume(run)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # refused: nothing changed
    with pytest.raises(ProblemMismatchError, match=r"not the recorded one \(domain\[2\]\.upper: recorded 3\.0, now"):
        multipoint.resume(run, problem=_narrower(ToyParabola(**OPTIONS)))
    # the problem passed in continues it as the registry's would have: the record of the same run made with the
    # registered problem, resumed by the command line, is the oracle
    multipoint.resume(run, problem=ToyParabola(**OPTIONS), n_measurements=N)
    python_run(tmp_path / "registered", 4)
    assert main(["resume", str(tmp_path / "registered"), "-n", str(N), "--quiet"]) == 0
    got, expected = content(run), content(tmp_path / "registered")
    for name in LINE_FILES:
        if name != "exits.jsonl":
            assert got[name] == expected[name], name


def _narrower(problem):
    from multipoint.contract.domain import JointDomain, Variable

    problem.domain = JointDomain(
        [
            Variable(v.name, v.lower, v.upper if v.role == "control" else 2.0, v.role, v.unit)
            for v in problem.domain.variables
        ]
    )
    return problem


def test_a_given_problem_other_than_the_recorded_one_is_refused(runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs / "python", run)
    with pytest.raises(ProblemMismatchError, match="problem_options.seed: recorded 0, now 4"):
        multipoint.resume(run, problem=make_problem("toy-parabola", **dict(OPTIONS, seed=4)))
    assert content(run) == content(runs / "python")


def test_a_record_can_say_how_to_rebuild_a_problem_built_otherwise(tmp_path):
    from multipoint_toys.parabola import ToyParabola

    python_run(
        tmp_path / "run", 3, problem=ToyParabola(**OPTIONS), problem_name="toy-parabola", problem_options=OPTIONS
    )
    assert read_record(tmp_path / "run").header.problem_options == OPTIONS
    with pytest.raises(ValueError, match="problem_options without problem_name"):
        RunRecord(tmp_path / "other", problem_options=OPTIONS)


# -- records of earlier formats ------------------------------------------------------------------------------


def test_records_of_format_2_read_report_and_resume(tmp_path, capsys):
    """The records of ``tests/core/records``, written by the code of format 2 from the command line (stopped by
    SIGTERM, resumed, verified) and from Python (without its problem's name)."""
    cli, py = read_record(RECORDS / "format2-cli"), read_record(RECORDS / "format2-python")
    assert (cli.header.record_format, py.header.record_format) == (2, 2)
    assert cli.header.problem_name == "toy-parabola" and py.header.problem_name is None
    assert cli.n_measured == 7 and py.n_measured == 5 and cli.header.known_optimum.value == pytest.approx(0.1**0.5)
    assert [len(cli.lines[f]) for f in ("stops.jsonl", "exits.jsonl", "verification.jsonl")] == [1, 2, 1]
    assert all(e.final is False for e in cli.estimates[:-1]) and cli.estimates[-1].final
    # the two records agree where they overlap: the same run (seed, options) made by the same code
    assert torch.equal(cli.X[:5], py.X) and torch.equal(cli.Y[:5], py.Y)
    for name in ("format2-cli", "format2-python"):
        assert main(["report", str(RECORDS / name), "--out", str(tmp_path / f"rep-{name}")]) == 0
    capsys.readouterr()

    old = tmp_path / "format2-cli"
    shutil.copytree(RECORDS / "format2-cli", old)
    assert main(["resume", str(old), "-n", "8", "--quiet"]) == 0
    kept = (RECORDS / "format2-cli" / "measurements.jsonl").read_bytes()
    assert (old / "measurements.jsonl").read_bytes().startswith(kept)  # nothing recorded was rewritten
    assert read_record(old).n_measured == 8 and json.loads((old / "run.json").read_text())["record_format"] == 2

    old = tmp_path / "format2-python"
    shutil.copytree(RECORDS / "format2-python", old)
    assert main(["resume", str(old), "--quiet"]) == 2
    assert "recorded from Python before record format 3" in capsys.readouterr().err
    named = tmp_path / "format2-python-named"  # the oracle: the same record with its problem's name, by the CLI
    shutil.copytree(RECORDS / "format2-python", named)
    header = json.loads((named / "run.json").read_text())
    (named / "run.json").write_text(
        json.dumps(dict(header, problem_name="toy-parabola", problem_options={"scan_points": 5}))
    )
    assert main(["resume", str(named), "-n", "7", "--quiet"]) == 0
    capsys.readouterr()
    multipoint.resume(old, problem=make_problem("toy-parabola", scan_points=5), n_measurements=7)
    got, expected = content(old), content(named)
    for name in LINE_FILES:
        if name != "exits.jsonl":
            assert got[name] == expected[name], name


def test_a_record_of_format_1_reads_and_reports(tmp_path):
    """Format 1: no ``record_format`` and no checksums (the format-2 record as format 1 wrote it)."""
    old = tmp_path / "run"
    shutil.copytree(RECORDS / "format2-cli", old)
    header = json.loads((old / "run.json").read_text())
    del header["record_format"]
    (old / "run.json").write_text(json.dumps(header))
    for name in LINE_FILES:
        if (old / name).exists():
            rows = read_jsonl(old / name)
            (old / name).write_text("".join(json.dumps(r) + "\n" for r in rows))
    recorded = read_record(old)
    assert recorded.header.record_format == 1 and recorded.n_measured == 7
    assert torch.equal(recorded.X, read_record(RECORDS / "format2-cli").X)
    assert main(["report", str(old), "--out", str(tmp_path / "rep")]) == 0


# -- errors name the file, the line, the field, the value and what was expected -----------------------------


def _rewrite(path: Path, index: int, **fields) -> None:
    """Set ``fields`` on line ``index`` of a record of format 1 (no checksums to mismatch)."""
    rows = read_jsonl(path)
    rows[index].update(fields)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


@pytest.mark.parametrize(
    "name, index, fields, message",
    [
        ("steps.jsonl", 1, dict(samples="x"), 'steps.jsonl, line 2: field samples: "x", expected an integer'),
        (
            "steps.jsonl",
            3,
            dict(sample_failures={"no fit": 1.5}),
            "steps.jsonl, line 4: field sample_failures.no fit: 1.5, expected an integer",
        ),
        ("estimates.jsonl", 0, dict(fallback=3), "estimates.jsonl, line 1: field fallback: 3, expected a text"),
        ("estimates.jsonl", 0, dict(objective_mean=True), "field objective_mean: true, expected a number"),
        (
            "stops.jsonl",
            0,
            dict(interrupted="yes"),
            'stops.jsonl, line 1: field interrupted: "yes", expected true or false',
        ),
        ("exits.jsonl", 1, dict(warnings="none"), 'exits.jsonl, line 2: field warnings: "none", expected a list'),
        (
            "diagnostics.jsonl",
            4,
            dict(scan={"variable": "z"}),
            "diagnostics.jsonl, line 5: field scan.settings is missing",
        ),
        (
            "verification.jsonl",
            0,
            dict(points=[[0.1, "a", 0.0]]),
            'verification.jsonl, line 1: field points[0][1]: "a", expected a number',
        ),
        (
            "run.json",
            None,
            dict(record_format=RECORD_FORMAT + 1),
            f"run.json: record_format {RECORD_FORMAT + 1}: written by a newer multipoint",
        ),
        ("run.json", None, dict(n_measurements=0), "run.json: field n_measurements: 0, expected at least 1"),
        (
            "run.json",
            None,
            dict(problem={"name": "p", "domain": [], "observables": ["y"]}),
            "run.json: field problem.domain: [], expected at least 1 entries",
        ),
    ],
)
def test_a_bad_field_is_named_with_its_value_and_what_was_expected(tmp_path, capsys, name, index, fields, message):
    old = tmp_path / "run"
    shutil.copytree(RECORDS / "format2-cli", old)
    header = json.loads((old / "run.json").read_text())
    header["record_format"] = 1  # no checksums: what only the field checks can judge
    if index is None:
        header.update(fields)
    (old / "run.json").write_text(json.dumps(header))
    if index is not None:
        _rewrite(old / name, index, **fields)
    with pytest.raises(RecordError) as info:
        read_record(old)
    assert message in str(info.value) and str(old / name) in str(info.value)
    assert main(["report", str(old), "--out", str(tmp_path / "rep")]) == 2
    assert main(["resume", str(old), "--quiet"]) == 2
    assert message in capsys.readouterr().err


def test_a_writer_cannot_write_a_field_the_format_does_not_have():
    from multipoint.record.record_format import MeasurementLine

    with pytest.raises(TypeError, match=r"MeasurementLine: fields \['colour'\] are not part of the record format"):
        MeasurementLine.of(step=0, point={"x": 0.0}, values={"y": 1.0}, reason=None, colour="red")
    line = MeasurementLine.of(
        step=0, point={"x": 0.0}, values={"y": float("nan")}, reason="lost", model_state=torch.ones(2)
    )
    assert line.values == {"y": None} and line.model_state == [1.0, 1.0]  # as it reads back


def test_a_line_that_cannot_be_written_never_costs_the_measurement(tmp_path):
    """A solver whose step says something the format cannot hold (a count that is a text): the run stops with the
    field named, after the measurement's line is written; the record resumes."""

    class Odd(MultipointBAX):
        def suggest(self):
            point = super().suggest()
            if self.n_observations == 1:
                self.last_step.sample_failures = {"no fit": "many"}
            return point

    problem = make_problem("toy-parabola", **OPTIONS)
    bax = Odd.for_problem(problem, BAXConfig(**BAX))
    with pytest.raises(RecordError, match='field sample_failures.no fit: "many", expected an integer'):
        bax.run(problem, 3, sinks=[RunRecord(tmp_path)])
    assert [r["step"] for r in read_jsonl(tmp_path / "measurements.jsonl")] == [0, 1]
    assert [r["step"] for r in read_jsonl(tmp_path / "steps.jsonl")] == [0]
    assert read_jsonl(tmp_path / "stops.jsonl")[0]["n_measured"] == 2
    assert multipoint.resume(tmp_path, n_measurements=3).X.shape == (3, 3)


def test_options_json_cannot_hold_are_recorded_as_a_problem_that_cannot_be_rebuilt(tmp_path):
    with pytest.warns(UserWarning, match="the run record cannot keep them, so it records the problem as not"):
        python_run(tmp_path / "run", 1, problem_name="toy-parabola", problem_options={"where": tmp_path})
    assert read_record(tmp_path / "run").header.problem_name is None
