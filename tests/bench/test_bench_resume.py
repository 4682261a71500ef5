"""``bench/paper.py --resume``: an interrupted benchmark runs only what it lacks, and nothing recorded is ever
replaced by accident (real Dask on loopback, Nelder-Mead on toy-parabola)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import paper  # noqa: E402

ARGS = [
    "--problems",
    "toy-parabola",
    "--noise",
    "0.05",
    "--algorithms",
    "nm",
    "--baseline-budget",
    "60",
    "--workers",
    "1",
    "--no-figures",
    "--name",
    "r",
]


def _bench(tmp_path, *extra):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, str(ROOT / "bench" / "paper.py"), *ARGS, "--out", str(tmp_path), *extra],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=ROOT,
    )


def test_resume_runs_only_the_missing_runs_and_an_existing_output_is_never_replaced_by_accident(tmp_path):
    # the interrupted benchmark: it had recorded seed 0 of two
    first = _bench(tmp_path, "--seeds", "1")
    assert first.returncode == 0, first.stderr[-3000:]
    output = tmp_path / "r.json"
    recorded = output.read_bytes()
    (seed0,) = json.loads(recorded)["runs"]

    # the same command again without --resume is refused before anything runs, the output untouched
    with pytest.raises(SystemExit, match=r"r\.json already holds 1 runs: pass --resume .* --overwrite"):
        paper.main([*ARGS, "--out", str(tmp_path), "--seeds", "2"])
    assert output.read_bytes() == recorded
    # resuming with other settings is refused too: the same keys would hold runs of two different benchmarks
    with pytest.raises(
        SystemExit,
        match=r"run nm/toy-parabola/noise=0\.05/seed=0 .* other settings \(budget: \[60\] "
        r"there, \[80\] now\)",
    ):
        paper.main([*(("80" if a == "60" else a) for a in ARGS), "--out", str(tmp_path), "--seeds", "2", "--resume"])
    assert output.read_bytes() == recorded

    resumed = _bench(tmp_path, "--seeds", "2", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "1 runs on" in resumed.stdout and "(1 kept from the earlier output)" in resumed.stdout
    runs = {r["key"]: r for r in json.loads(output.read_text())["runs"]}
    assert set(runs) == {f"nm/toy-parabola/noise=0.05/seed={s}" for s in (0, 1)}
    assert runs[seed0["key"]] == seed0  # kept as recorded, not run again
    assert {r["n_seeds"] for r in json.loads(output.read_text())["summary"]} == {2}

    again = _bench(tmp_path, "--seeds", "2", "--overwrite")  # replacing is possible, when asked for
    assert again.returncode == 0, again.stderr[-3000:]
    replaced = {r["key"]: r for r in json.loads(output.read_text())["runs"]}
    assert set(replaced) == set(runs) and replaced[seed0["key"]]["ratio"] == seed0["ratio"]  # same seed, same run
