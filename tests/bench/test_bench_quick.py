"""``bench/paper.py --quick`` end to end: real Dask on loopback, real BAX and baselines on toy-parabola."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "paper.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "quick.json").read_text())


def test_every_run_is_there_with_its_files(quick):
    out, data = quick
    keys = {r["key"] for r in data["runs"]}
    assert keys == {f"{a}/toy-parabola/noise=0.05/seed={s}" for a in ("bax", "bo", "bo-package", "nm") for s in (0, 1)}
    # by default the runs go to worker processes of a local cluster on loopback
    assert all(r["ran_on"]["worker"].startswith("tcp://127.0.0.1:") for r in data["runs"])
    assert sorted(Path(p).name for p in data["files"]["figures"]) == [
        "quick_fig6_toy-parabola_noise0.05.png",
        "quick_fig7_toy-parabola.png",
    ]
    for p in data["files"]["figures"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # one row per algorithm in the benchmark's own table and one in the paper's plotting convention
    table = (out / "quick_table.md").read_text()
    for label in ("Multipoint-BAX", "BO (GP-UCB)", "BO (the paper's package GP)", "Nelder-Mead"):
        assert sum(line.startswith("| toy-parabola") and label in line for line in table.splitlines()) == 2


def test_curves_are_consistent_with_the_known_optimum(quick):
    _, data = quick
    for r in data["runs"]:
        m, ratio, budget = r["measurements"], r["ratio"], r["spec"]["budget"]
        assert m == sorted(m) and len(m) == len(ratio) and m[-1] <= budget + 13
        finite = [x for x in ratio if not math.isnan(x)]
        assert finite, r["key"]
        # the optimum is the true minimum: no setting can be below it
        assert min(finite) >= 1 - 1e-9, r["key"]
        if r["spec"]["algorithm"] in ("bo", "bo-package", "nm"):
            best = [x for x in r["best_measured"] if not math.isnan(x)]
            assert all(b <= a for a, b in zip(best, best[1:])), r["key"]  # best so far never gets worse
            assert m[-1] >= budget
        else:
            assert m[-1] == budget  # BAX's final estimate is after its last measurement


def test_summary_matches_the_curves(quick):
    _, data = quick
    rows = {r["algorithm"]: r for r in data["summary"]}
    assert set(rows) == {"bax", "bo", "bo-package", "nm"}
    for algo, row in rows.items():
        runs = [r for r in data["runs"] if r["spec"]["algorithm"] == algo]
        assert row["n_seeds"] == 2
        # quartiles are ordered and within a tolerance of 10% can only be reached no later than of 5%
        q1, med, q3 = row["stay_10"]
        assert q1 <= med <= q3
        assert row["first_10"][1] <= row["first_5"][1]
        reached = sum(r["ratio"][-1] <= 1.10 for r in runs)
        assert row["reached_10"] == reached


def _bench_module(stem: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"{stem}_bench", ROOT / "bench" / f"{stem}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _paper_module():
    return _bench_module("paper")


def _outputs_module():
    return _bench_module("paper_outputs")


def test_mean_curve_checkpoints_by_hand():
    # two held curves whose mean is known by hand: A is 1.3 until 60 then 1.02, B 1.2 until 120 then 1.04
    outputs = _outputs_module()
    spec = dict(problem="p", noise=0.1, algorithm="bax", budget=200, observable=None, bax={}, variant=None)
    runs = [
        dict(spec=dict(spec, seed=0), measurements=[10, 60], ratio=[1.3, 1.02], wall_time=1.0),
        dict(spec=dict(spec, seed=1), measurements=[10, 120], ratio=[1.2, 1.04], wall_time=1.0),
    ]
    (row,) = outputs.summarise(runs)
    assert row["mean_at_50"] == pytest.approx([1.25, 0.05])  # std (ddof 1) 0.0707 / sqrt(2)
    assert row["mean_at_100"] == pytest.approx([1.11, 0.09])
    assert row["mean_at_200"] == pytest.approx([1.03, 0.01])
    assert row["mean_curve_5"] == row["mean_curve_10"] == 120  # at 119 the mean is still 1.11
    assert "1.030 ± 0.010" in outputs.table_markdown([row], {})
    # with a BO run that is at 1.03 from 100 to the end of its 3000: BAX's mean curve gets there at 120
    bo = dict(
        spec=dict(spec, algorithm="bo", budget=3000, seed=0), measurements=[18, 100], ratio=[1.2, 1.03], wall_time=1.0
    )
    rows = {r["algorithm"]: r for r in outputs.summarise(runs + [bo])}
    assert rows["bax"]["bo_final_mean"] == pytest.approx(1.03)
    assert (rows["bax"]["bo_final_mean_from"], rows["bax"]["bax_to_bo_final_mean"]) == (100, 120)
    assert "is there from 100; BAX's mean curve from 120" in outputs.table_markdown(list(rows.values()), {})
    # a second BO baseline is compared on its own keys: at 1.2 from 100, BAX's mean (1.11) is below it from 60
    bop = dict(bo, spec=dict(bo["spec"], algorithm="bo-package"), ratio=[1.3, 1.2])
    rows = {r["algorithm"]: r for r in outputs.summarise(runs + [bo, bop])}
    assert rows["bax"]["bo_final_mean"] == pytest.approx(1.03)
    assert rows["bax"]["bo_package_final_mean"] == pytest.approx(1.2)
    assert (rows["bax"]["bo_package_final_mean_from"], rows["bax"]["bax_to_bo_package_final_mean"]) == (100, 60)
    assert "BO (the paper's package GP)'s mean curve ends at 1.200" in outputs.table_markdown(list(rows.values()), {})


def test_a_replay_with_the_runs_own_settings_reproduces_its_curve(quick):
    # the estimate never feeds the next suggestion: replaying the recorded measurements through the same fits
    # must give the recorded curve exactly; other estimate settings give another curve on the same data
    _, data = quick
    paper = _paper_module()
    bax_runs = [r for r in data["runs"] if r["spec"]["algorithm"] == "bax"]
    assert bax_runs
    for run in bax_runs:
        again = paper.replay_one(run, {}, None)
        assert again["key"] == run["key"] and again["measurements"] == run["measurements"]
        assert again["ratio"] == run["ratio"]
        assert again["estimate_controls"] == run["estimate_controls"]
    other = paper.replay_one(bax_runs[0], {"estimate_samples": 64}, "est64")
    assert other["key"].startswith("bax/est64/") and other["measurements"] == bax_runs[0]["measurements"]
    assert other["points"] == bax_runs[0]["points"]
    with pytest.raises(ValueError, match="n_samples"):
        paper.replay_one(bax_runs[0], {"n_samples": 8}, None)  # would change the measurements


def test_bax_config_flag_refuses_fields_the_benchmark_sets_itself():
    # n_samples in --bax-config used to be silently replaced by --bax-samples' default (32)
    paper = _paper_module()
    assert paper.parse_bax_config('{"estimate_halflife": 40}') == {"estimate_halflife": 40}
    with pytest.raises(SystemExit, match="n_samples=64.*--bax-samples"):
        paper.parse_bax_config('{"n_samples": 64}')
    with pytest.raises(SystemExit, match="n_initial.*--bax-initial"):
        paper.parse_bax_config('{"n_initial": 5}')
    with pytest.raises(SystemExit, match="estimate_halflif"):
        paper.parse_bax_config('{"estimate_halflif": 5}')  # a misspelt field, refused before any run
    with pytest.raises(SystemExit, match="JSON object"):
        paper.parse_bax_config("[1, 2]")


def test_a_replay_refuses_settings_that_would_change_the_measurements_before_any_worker(quick, tmp_path):
    out, _ = quick
    paper = _paper_module()
    with pytest.raises(SystemExit, match=r"\['n_features'\]: a replay can only change"):
        paper.main(
            ["--reestimate", str(out / "quick.json"), "--bax-config", '{"n_features": 64}', "--out", str(tmp_path)]
        )
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


def test_reestimate_from_the_command_line(quick, tmp_path):
    out, data = quick
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "paper.py"),
            "--reestimate",
            str(out / "quick.json"),
            "--bax-config",
            '{"estimate_samples": 16}',
            "--variant",
            "est16",
            "--workers",
            "1",
            "--no-figures",
            "--out",
            str(tmp_path),
            "--name",
            "again",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "again.json").read_text())
    recorded = {r["key"]: r for r in data["runs"] if r["spec"]["algorithm"] == "bax"}
    assert {r["replay_of"] for r in again["runs"]} == set(recorded)
    for r in again["runs"]:
        assert r["spec"]["variant"] == "est16" and r["spec"]["bax"]["config"]["estimate_samples"] == 16
        assert r["points"] == recorded[r["replay_of"]]["points"]


def test_merge_unites_runs_once_each_and_names_its_sources(quick, tmp_path):
    # two partial outputs sharing one run, then a merge of that merge with a third file: every run once, the
    # summary recomputed from the union, and the table names the three leaf files (not a nested JSON blob)
    _, data = quick
    paper = _paper_module()
    runs = data["runs"]
    parts = {"a": runs[:4], "b": runs[3:], "c": runs[:1]}
    for name, part in parts.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(dict(settings={"seeds": 2}, runs=part)))
    first = paper.merge([str(tmp_path / "a.json"), str(tmp_path / "b.json")], str(tmp_path), "ab", False)
    paths = paper.merge([first["json"], str(tmp_path / "c.json")], str(tmp_path), "abc", False)
    merged = json.loads(Path(paths["json"]).read_text())
    assert sorted(r["key"] for r in merged["runs"]) == sorted(r["key"] for r in runs)
    assert {r["algorithm"]: r["n_seeds"] for r in merged["summary"]} == {"bax": 2, "bo": 2, "bo-package": 2, "nm": 2}
    table = Path(paths["table"]).read_text()
    assert "Merged from 3 output files" in table and "`a.json`, `b.json`, `c.json`" in table


def test_a_relabelled_rerun_takes_the_place_of_the_runs_it_redid(quick, tmp_path):
    # a re-run of the BAX runs under a variant name, relabelled to the default in a merge after the old
    # file: same keys as the old runs, so each key counts once and it is the re-run's curve that stays
    _, data = quick
    paper = _paper_module()
    old = data["runs"]
    redo = [
        dict(r, spec=dict(r["spec"], variant="redo"), ratio=[1.0 + 0.5 * r["spec"]["seed"]] * len(r["ratio"]))
        for r in old
        if r["spec"]["algorithm"] == "bax"
    ]
    for r in redo:
        r["key"] = paper.RunSpec(**r["spec"]).key
    (tmp_path / "old.json").write_text(json.dumps(dict(settings={"seeds": 2}, runs=old)))
    (tmp_path / "redo.json").write_text(json.dumps(dict(settings={"seeds": 2}, runs=redo)))
    relabel = paper.parse_relabel(["redo=default"])
    assert relabel == {"redo": None}
    paths = paper.merge([str(tmp_path / "old.json"), str(tmp_path / "redo.json")], str(tmp_path), "m", False, relabel)
    merged = {r["key"]: r for r in json.loads(Path(paths["json"]).read_text())["runs"]}
    assert sorted(merged) == sorted(r["key"] for r in old)
    for key, run in merged.items():
        if run["spec"]["algorithm"] == "bax":
            assert run["spec"]["variant"] is None and run["relabelled_from"] == key.replace("bax/", "bax/redo/")
            assert run["ratio"][0] == 1.0 + 0.5 * run["spec"]["seed"]
        else:
            assert "relabelled_from" not in run
    assert Path(paths["table"]).read_text().count("variant `redo` relabelled `default`") == 1
    # a re-run completed in a second merge with the same rename names it once
    again = paper.merge([paths["json"], str(tmp_path / "redo.json")], str(tmp_path), "m2", False, relabel)
    assert Path(again["table"]).read_text().count("variant `redo` relabelled `default`") == 1
    with pytest.raises(ValueError, match="'redo'.*expected OLD=NEW"):
        paper.parse_relabel(["redo"])


def test_reaverage_with_the_runs_own_halflife_reproduces_its_curve(quick):
    # the recommendation averages recorded minimisers: derived offline with the half-life the run used (the
    # default), it must give the run's own curve; with half-life 0 it recommends each estimate's minimiser
    _, data = quick
    paper = _paper_module()
    from multipoint.optimiser.bax import BAXConfig

    halflife = BAXConfig().estimate_halflife
    for run in (r for r in data["runs"] if r["spec"]["algorithm"] == "bax"):
        again = paper.reaverage_one(run, halflife, None)
        assert again["key"] == run["key"] and again["reaverage_of"] == run["key"]
        assert np.allclose(again["estimate_controls"], run["estimate_controls"], rtol=0, atol=1e-12)
        assert again["ratio"] == pytest.approx(run["ratio"], rel=1e-12)
        latest = paper.reaverage_one(run, 0, "argmin")
        assert latest["key"].startswith("bax/argmin/") and latest["spec"]["bax"]["config"]["estimate_halflife"] == 0
        assert latest["estimate_controls"] == run["estimate_argmin"] and "points" not in latest
    moved = [
        r for r in data["runs"] if r["spec"]["algorithm"] == "bax" and r["estimate_argmin"] != r["estimate_controls"]
    ]
    assert moved  # the runs' minimisers did move, so the two rules differ


def test_reaverage_needs_its_halflife():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "paper.py"), "--reaverage", "x.json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 2 and "--reaverage and --halflife go together" in proc.stderr


def test_running_best_is_the_prefix_minimum_and_gets_its_own_table(quick):
    # the paper's plotting convention: the best true objective so far; never above the run's own curve
    out, data = quick
    outputs = _outputs_module()
    for run in data["runs"]:
        best = outputs.running_best(run)["ratio"]
        assert best == [min(run["ratio"][: i + 1]) for i in range(len(run["ratio"]))]
    by = {r["algorithm"]: r for r in data["summary"]}
    for r in data["summary_running_best"]:
        for n in outputs.CHECKPOINTS:
            if math.isfinite(r[f"mean_at_{n}"][0]):
                assert r[f"mean_at_{n}"][0] <= by[r["algorithm"]][f"mean_at_{n}"][0] + 1e-12
    table = (out / "quick_table.md").read_text()
    head, paper_view = table.split("## The paper's plotting convention: the best true objective so far")
    assert sum(line.startswith("| toy-parabola") for line in paper_view.splitlines()) == 4  # one row per algorithm


def test_problems_that_cannot_be_benchmarked_are_refused_before_any_worker(tmp_path, monkeypatch):
    paper = _paper_module()
    monkeypatch.delenv("MULTIPOINT_LCLS_NN_DIR", raising=False)
    common = ["--noise", "0.05", "--seeds", "1", "--algorithms", "nm", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"--problems no-such-problem: could not be built \(UnknownProblemError: "):
        paper.main(["--problems", "toy-parabola", "no-such-problem", *common])
    with pytest.raises(
        SystemExit,
        match=r"--problems emittance-lcls-nn-files: could not be built \(FileNotFoundError: "
        r"LUME model: none given.*MULTIPOINT_LCLS_NN_DIR",
    ):
        paper.main(["--problems", "emittance-lcls-nn-files", *common])
    # the user's NN files (here a random network in their format) have no measurable emittance: no optimum
    pytest.importorskip("lume_torch")
    sys.path.insert(0, str(ROOT / "tests" / "simulator"))
    import lume_files
    from multipoint_emittance.simulator import nn_truth

    nn = tmp_path.parent / f"{tmp_path.name}-nn"
    lume_files.write_published_format(nn)
    monkeypatch.setenv("MULTIPOINT_LCLS_NN_DIR", str(nn))
    monkeypatch.setenv(nn_truth.CACHE_ENV, str(nn / "cache"))
    monkeypatch.setattr(nn_truth, "ADAPTIVE_GRID", 2)
    # (with the waist required in every scan: a one-sided fit, the problem's default, finds an emittance there)
    waist = json.dumps({"virtual": {"require_waist": True}, "adaptive": {"require_waist": True}})
    with pytest.raises(
        SystemExit,
        match=r"--problems emittance-lcls-nn-files: could not be built \(ValueError: ground "
        r"truth .*the adaptive scan failed at all 8 grid points",
    ):
        paper.main(["--problems", "emittance-lcls-nn-files", "--problem-options", waist, *common])
    assert not list(tmp_path.iterdir())  # nothing started, nothing written
