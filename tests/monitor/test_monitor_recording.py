"""The recording of a monitored run, read back with rerun's own reader and checked against the run record."""

from __future__ import annotations

import math

import pytest
import rerun as rr
from rrd_helpers import N_MEASUREMENTS, read_jsonl, read_recording

SCALARS = "Scalars:scalars"


@pytest.fixture(scope="module")
def run(recorded_run):
    run_dir, rrd, rc = recorded_run
    assert rc == 0
    return dict(
        dir=run_dir,
        rrd=rrd,
        rec=read_recording(rrd),
        measurements=read_jsonl(run_dir / "measurements.jsonl"),
        steps={r["step"]: r for r in read_jsonl(run_dir / "steps.jsonl")},
        estimates=read_jsonl(run_dir / "estimates.jsonl"),
        diagnostics=read_jsonl(run_dir / "diagnostics.jsonl"),
    )


def _series(rec, path):
    """(step, value) of a scalar entity, static rows left out."""
    return [(s, row[SCALARS][0]) for s, row in rec[path] if s is not None and SCALARS in row]


def _same(a, b):
    return (a is None and math.isnan(b)) or a == b


def test_entity_paths(run):
    expected = {
        "/run/info",
        "/measurements/values/size",
        "/measurements/log",
        *(f"/measurements/point/{n}" for n in ("x1", "x2", "z")),
        *(f"/controls/{c}/{k}" for c in ("x1", "x2") for k in ("measured", "estimate", "argmin")),
        *(
            f"/estimate/objective/{k}"
            for k in (
                "mean",
                "plus_std",
                "minus_std",
                "at_posterior_mean",
                "samples",
                "true",
                "interval_low",
                "interval_high",
            )
        ),
        "/estimate/valid_samples",
        "/posterior_scan/size/data",
        "/posterior_scan/size/data/samples",
        "/posterior_scan/size/data/mean",
        "/posterior_scan/size/data/measured",
        "/posterior_scan/size/axes",
        "/posterior_scan/size/axes/ticks",
        "/eig/slice",
        "/eig/slice/chosen",
        "/eig/slice/path",
        "/eig/value",
        "/convergence/prediction_error/size",
        "/convergence/z_score/size",
        *(
            f"/timing/{k}"
            for k in ("fit", "sampling", "virtual_objective", "acquisition", "total", "measure", "step", "monitor")
        ),
    }
    missing = expected - set(run["rec"])
    assert not missing, f"not in the recording: {sorted(missing)}"


def test_one_measurement_per_step_equal_to_the_record(run):
    rec, meas = run["rec"], run["measurements"]
    assert [m["step"] for m in meas] == list(range(N_MEASUREMENTS))
    values = _series(rec, "/measurements/values/size")
    assert [s for s, _ in values] == list(range(N_MEASUREMENTS))  # exactly one row per step
    for (s, v), m in zip(values, meas):
        assert _same(m["values"]["size"], v)
    for name in ("x1", "x2", "z"):
        got = _series(rec, f"/measurements/point/{name}")
        assert got == [(m["step"], m["point"][name]) for m in meas]
    for c in ("x1", "x2"):
        assert _series(rec, f"/controls/{c}/measured") == [(m["step"], m["point"][c]) for m in meas]
    log = [(s, row["TextLog:text"][0]) for s, row in rec["/measurements/log"]]
    assert [s for s, _ in log] == list(range(N_MEASUREMENTS))
    assert all(f"size={m['values']['size']:.6g}" in text for (_, text), m in zip(log, meas))


def test_wall_clock_timeline_is_the_measurement_time(run):
    import pyarrow as pa

    chunks = [
        c
        for c in rr.chunk.RrdReader(str(run["rrd"])).stream().to_chunks()
        if c.entity_path == "/measurements/values/size" and not c.is_static
    ]
    wall = []
    for c in chunks:
        b = c.to_record_batch()
        wall += b.column("wall_time").cast(pa.int64()).to_pylist()
    recorded = [round(m["time"] * 1e9) for m in run["measurements"]]
    assert len(wall) == len(recorded)
    assert all(abs(a - b) < 2000 for a, b in zip(sorted(wall), recorded))  # ns: float seconds round-trip


def test_estimates_equal_the_record(run):
    rec = run["rec"]
    per_step = [e for e in run["estimates"] if not e.get("final")]
    final = [e for e in run["estimates"] if e.get("final")]
    assert per_step and final
    mean = dict(_series(rec, "/estimate/objective/mean"))
    for e in per_step + final:
        assert mean[e["step"]] == e["objective_mean"]
    plus = dict(_series(rec, "/estimate/objective/plus_std"))
    for e in per_step:
        assert plus[e["step"]] == pytest.approx(e["objective_mean"] + e["objective_std"], rel=1e-12)
    # the reported interval (the model pooled with its rougher copy), as the record has it
    low, high = (
        dict(_series(rec, "/estimate/objective/interval_low")),
        dict(_series(rec, "/estimate/objective/interval_high")),
    )
    for e in per_step + final:
        if None in e["interval"]:  # no member defined: nothing to plot
            assert e["step"] not in low
        else:
            assert [low[e["step"]], high[e["step"]]] == e["interval"]
    assert any(None not in e["interval"] for e in per_step)
    for c in ("x1", "x2"):
        est = dict(_series(rec, f"/controls/{c}/estimate"))
        assert all(est[e["step"]] == e["controls"][c] for e in per_step + final)
        argmin = dict(_series(rec, f"/controls/{c}/argmin"))
        assert all(argmin[e["step"]] == e["argmin"][c] for e in per_step + final)
    # the spread is over the posterior samples: one value per sample that succeeded
    samples = {s: row[SCALARS] for s, row in rec["/estimate/objective/samples"] if s is not None}
    valid = dict(_series(rec, "/estimate/valid_samples"))
    for e in per_step:
        assert len(samples[e["step"]]) == e["n_valid"] == valid[e["step"]]
        assert sum(samples[e["step"]]) / e["n_valid"] == pytest.approx(e["objective_mean"], rel=1e-9)


def test_prediction_error_and_timings_equal_the_record(run):
    rec, steps = run["rec"], run["steps"]
    err = dict(_series(rec, "/convergence/prediction_error/size"))
    z = dict(_series(rec, "/convergence/z_score/size"))
    model_steps = [s for s, r in steps.items() if r["predicted_mean"] is not None]
    assert sorted(err) == model_steps and len(model_steps) == N_MEASUREMENTS - 4
    for m in run["measurements"]:
        s = steps[m["step"]]
        if s["predicted_mean"] is None:
            continue
        e = m["values"]["size"] - s["predicted_mean"][0]
        assert err[m["step"]] == pytest.approx(e, rel=1e-12, abs=1e-15)
        assert z[m["step"]] == pytest.approx(e / s["predicted_std"][0], rel=1e-12, abs=1e-15)
    for part in ("fit", "virtual_objective", "acquisition", "total"):
        got = dict(_series(rec, f"/timing/{part}"))
        assert got == {s: r["timings"][part] for s, r in steps.items() if r["timings"]}
    measure = dict(_series(rec, "/timing/measure"))
    assert measure == {m["step"]: m["measure_seconds"] for m in run["measurements"]}
    value = dict(_series(rec, "/eig/value"))
    assert value == {s: r["acquisition"] for s, r in steps.items() if r["kind"] == "eig"}


def test_posterior_scan_is_the_diagnostics_record(run):
    """The curves drawn at the last step are the final scan of diagnostics.jsonl, in physical units."""
    rec = run["rec"]
    final = [d for d in run["diagnostics"] if d["kind"] == "final"][-1]
    scan = final["scan"]
    last = lambda path: [row for s, row in rec[path] if s is not None][-1]  # noqa: E731
    strips = last("/posterior_scan/size/data/samples")["LineStrips2D:strips"]
    assert len(strips) == len(scan["samples"]["size"]) == 8  # one curve per posterior sample
    for strip, curve in zip(strips, scan["samples"]["size"]):
        assert [p[0] for p in strip] == pytest.approx(scan["settings"], rel=1e-6)
        assert [p[1] for p in strip] == pytest.approx(curve, rel=1e-6)
    mean = last("/posterior_scan/size/data/mean")["LineStrips2D:strips"][0]
    assert [p[1] for p in mean] == pytest.approx(scan["mean"]["size"], rel=1e-6)
    pts = last("/posterior_scan/size/data/measured")["Points2D:positions"]
    assert [p[0] for p in pts] == pytest.approx(scan["measured"]["settings"], rel=1e-6)
    # the neighbours really are the measurements near the final estimate
    meas = {m["step"]: m for m in run["measurements"]}
    for s, zv in zip(scan["measured"]["steps"], scan["measured"]["settings"]):
        assert meas[s]["point"]["z"] == pytest.approx(zv)
        d2 = sum(((meas[s]["point"][c] - final["controls"][c]) / 2.0) ** 2 for c in ("x1", "x2")) / 2
        assert math.sqrt(d2) <= scan["radius"] + 1e-12
    # the transform maps the value range onto the canvas: the curves' extremes land inside it
    tf = last("/posterior_scan/size/data")
    (sx, sy, _), (tx, ty, _) = tf["Transform3D:scale"][0], tf["Transform3D:translation"][0]
    ys = [ty + sy * p[1] for strip in strips for p in strip]
    xs = [tx + sx * p[0] for strip in strips for p in strip]
    assert min(xs) == pytest.approx(0.0, abs=1e-3) and max(xs) == pytest.approx(100.0, abs=1e-3)
    assert 0.0 <= min(ys) and max(ys) <= 60.0


def test_eig_slice(run):
    rec = run["rec"]
    images = [(s, row) for s, row in rec["/eig/slice"] if s is not None]
    assert [s for s, _ in images] == [s for s, r in run["steps"].items() if r["kind"] == "eig"]
    import numpy as np

    buf = np.frombuffer(bytes(images[-1][1]["DepthImage:buffer"][0]), dtype=np.float32)
    assert buf.size == 32 * 32
    assert np.isfinite(buf).all() and (buf >= 0).all()  # conditioning on a path never adds uncertainty
    chosen = [row for s, row in rec["/eig/slice/chosen"] if s is not None][-1]["Points2D:positions"][0]
    assert 0 <= chosen[0] <= 32 and 0 <= chosen[1] <= 32


def test_true_objective_is_the_problems(run):
    from multipoint.contract.registry import make_problem

    problem = make_problem("toy-parabola", scan_points=7, seed=5)
    import torch

    true = dict(_series(run["rec"], "/estimate/objective/true"))
    for e in run["estimates"]:
        c = torch.tensor([[e["controls"]["x1"], e["controls"]["x2"]]], dtype=torch.float64)
        assert true[e["step"]] == pytest.approx(float(problem.true_objective(c)[0]), rel=1e-12)


def test_blueprint_and_run_info_are_in_the_file(run):
    reader = rr.chunk.RrdReader(str(run["rrd"]))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    info = run["rec"]["/run/info"][0][1]["TextDocument:text"][0]
    assert "toy-parabola" in info and "| z | measurement |" in info
