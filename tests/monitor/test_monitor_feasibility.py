"""The monitor's P(success) slice beside the EIG slice, read back from the recording of a run with failures."""

from __future__ import annotations

import pytest
import yaml
from rrd_helpers import FAST_CONFIG, read_jsonl, read_recording

SCALARS = "Scalars:scalars"


@pytest.fixture(scope="module")
def cutoff_run(tmp_path_factory):
    """``multipoint run toy-cutoff ... --rerun`` with a cutoff low enough that the initial design fails often."""
    from multipoint.cli.main import main

    base = tmp_path_factory.mktemp("feasibility")
    cfg = base / "fast.yaml"
    config = {"bax": dict(FAST_CONFIG["bax"]), "problem": {"scan_points": 7, "seed": 5, "cutoff_at_0": 0.0}}
    cfg.write_text(yaml.safe_dump(config))
    run_dir, rrd = base / "run", base / "rec" / "run.rrd"
    rc = main(
        [
            "run",
            "toy-cutoff",
            "--measurements",
            "10",
            "--config",
            str(cfg),
            "--out",
            str(run_dir),
            "--rerun",
            str(rrd),
            "--quiet",
        ]
    )
    assert rc in (0, 3)
    return dict(
        dir=run_dir,
        rec=read_recording(rrd),
        steps={r["step"]: r for r in read_jsonl(run_dir / "steps.jsonl")},
        measurements=read_jsonl(run_dir / "measurements.jsonl"),
    )


def test_p_success_of_each_chosen_point_is_the_records(cutoff_run):
    rec, steps = cutoff_run["rec"], cutoff_run["steps"]
    logged = {s: row[SCALARS][0] for s, row in rec["/feasibility/p_success"] if s is not None}
    assert logged == {s: pytest.approx(r["p_success"], rel=1e-6) for s, r in steps.items()}
    assert any(m["reason"] for m in cutoff_run["measurements"])  # the run did see failures
    model_based = [r for r in steps.values() if r["kind"] != "initial"]
    assert model_based and all(r["feasibility_fit"]["n_failed"] > 0 for r in model_based)
    assert all(0.0 <= r["p_success"] <= 1.0 for r in model_based)


def test_p_success_slice_beside_the_eig_slice(cutoff_run):
    import numpy as np

    rec = cutoff_run["rec"]
    eig_steps = [s for s, _ in rec["/eig/slice"] if s is not None]
    p_rows = [(s, row) for s, row in rec["/feasibility/slice"] if s is not None]
    assert eig_steps and [s for s, _ in p_rows] == eig_steps  # one P(success) image per EIG image
    buf = np.frombuffer(bytes(p_rows[-1][1]["DepthImage:buffer"][0]), dtype=np.float32)
    assert buf.size == 32 * 32 and (buf >= 0).all() and (buf <= 1).all()
    # the slice runs over (x1, z): the failing region (z above the cutoff 0 - 1.2 x1) is believed less measurable
    img = buf.reshape(32, 32)  # row 0: z high
    assert float(img[:4].mean()) < float(img[-4:].mean())
    assert [s for s, _ in rec["/feasibility/slice/chosen"] if s is not None] == eig_steps


def test_report_shows_where_failures_happened_and_the_models_belief(cutoff_run, tmp_path):
    from multipoint.views.report import RunData, feasibility_belief, write_report

    written = write_report(cutoff_run["dir"], tmp_path / "rep")
    assert tmp_path / "rep" / "feasibility.png" in written and (tmp_path / "rep" / "feasibility.png").stat().st_size
    summary = (tmp_path / "rep" / "summary.md").read_text()
    steps, meas = cutoff_run["steps"], cutoff_run["measurements"]
    model_based = [s for s, r in steps.items() if r["kind"] != "initial"]
    n_bad = sum(meas[s]["reason"] is not None for s in model_based)
    assert f"Of the {len(model_based)} model-based measurements {n_bad} failed" in summary
    assert "](feasibility.png)" in summary
    (xa, xb), a, b, P = feasibility_belief(RunData(cutoff_run["dir"]))
    assert (xa, xb) == ("x1", "z") and P.shape == (60, 60)
    # the belief refitted from the record: z high (above the cutoff 0 - 1.2 x1 for x1 > -0.5) less measurable
    assert float(P[-10:].mean()) < float(P[:10].mean())


def test_report_of_a_run_without_failures_has_no_feasibility_figure(tmp_path):
    from multipoint.cli.main import main
    from multipoint.views.report import write_report

    cfg = tmp_path / "fast.yaml"
    cfg.write_text(yaml.safe_dump({"bax": dict(FAST_CONFIG["bax"]), "problem": {"scan_points": 7, "seed": 5}}))
    assert (
        main(
            [
                "run",
                "toy-parabola",
                "--measurements",
                "5",
                "--config",
                str(cfg),
                "--out",
                str(tmp_path / "r"),
                "--quiet",
            ]
        )
        == 0
    )
    written = write_report(tmp_path / "r")
    assert not any(p.name == "feasibility.png" for p in written)


def test_the_record_console_and_report_count_the_samples_the_procedure_failed_on(tmp_path, capsys):
    """A toy-cutoff whose sweep is measurable only below z = -1.5 (declared: the initial design stays there): two of
    the 7 settings, too few for the quadratic fit, so on the samples as the experiment would see them the
    procedure fails everywhere, and says why."""
    from multipoint.cli.main import main
    from multipoint.views.report import write_report

    cfg = tmp_path / "fast.yaml"
    config = {
        "bax": dict(FAST_CONFIG["bax"]),
        "problem": {"scan_points": 7, "seed": 5, "cutoff_at_0": -1.5, "cutoff_slope": 0.0, "known_constraint": True},
    }
    cfg.write_text(yaml.safe_dump(config))
    rc = main(["run", "toy-cutoff", "--measurements", "8", "--config", str(cfg), "--out", str(tmp_path / "r")])
    assert rc == 3  # finished with warnings: most measurements failed, no estimate
    console = capsys.readouterr().err
    steps = read_jsonl(tmp_path / "r" / "steps.jsonl")
    model_based = [r for r in steps if r["kind"] != "initial"]
    assert model_based
    for r in model_based:
        assert r["samples"] == FAST_CONFIG["bax"]["n_samples"]
        assert r["sample_failures"] == {"the scan's reduction gave no value": r["samples"]}, r["sample_failures"]
        assert f"{r['samples']} of {r['samples']} samples failed (the scan's reduction gave no value" in console
    estimates = read_jsonl(tmp_path / "r" / "estimates.jsonl")
    assert estimates and all(e["fallback"] == "none defined" for e in estimates)
    write_report(tmp_path / "r", tmp_path / "rep")
    summary = (tmp_path / "rep" / "summary.md").read_text()
    total = sum(r["samples"] for r in model_based)
    assert f"{total} of {total} sample runs (100%)" in summary
