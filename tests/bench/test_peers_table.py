"""``bench/peers.py``'s outputs without the peer's environment: its records merge into the side-by-side table
next to Multipoint-BAX's (``paper_outputs.side_by_side_table``), on synthetic runs whose numbers are known.

The peer itself (Xopt with bax-algorithms) runs in an environment the script builds; CI does not build it, so
these tests give the table code records of the form ``run_peer`` writes and check every cell by hand.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import paper  # noqa: E402
import paper_outputs  # noqa: E402
import peers  # noqa: E402

PROBLEM = "emittance-lcls-sim"


def peer_run(seed: int, ratio: list[float], wall: float, variant: str | None = None, budget: int = 30) -> dict:
    """A record as ``peers.run_peer`` writes it: estimates every 5 measurements from the 10 random ones."""
    spec = dict(
        algorithm=peers.PEER,
        problem=PROBLEM,
        noise=0.1,
        seed=seed,
        budget=budget,
        observable=None,
        bax={"n_initial": 10},
        variant=variant,
        problem_options=None,
    )
    return dict(
        key=peers.run_key(spec),
        spec=spec,
        optimum=1.0,
        measurements=list(range(10, budget + 1, 5)),
        ratio=ratio,
        wall_time=wall,
        n_initial=10,
        step_seconds=[1.0] * (budget - 10),
    )


def bax_run(seed: int, ratio: list[float], wall: float) -> dict:
    """A Multipoint-BAX record of ``paper.json``: budget 60, estimates every 5 measurements."""
    spec = dict(
        algorithm="bax",
        problem=PROBLEM,
        noise=0.1,
        seed=seed,
        budget=60,
        observable=None,
        bax={"n_samples": 32, "n_initial": 10, "estimate_every": 5},
        variant=None,
    )
    return dict(
        key=f"bax/{PROBLEM}/noise=0.1/seed={seed}",
        spec=spec,
        optimum=1.0,
        measurements=list(range(10, 61, 5)),
        ratio=ratio,
        wall_time=wall,
    )


# the peer's mean-prediction curves at 10, 15, ..., 30: within 5% to the end from 25, never, from 10
PEER = [
    peer_run(0, [1.2, 1.04, 1.1, 1.03, 1.02], 40.0),
    peer_run(1, [1.2, 1.1, 1.04, 1.03, 1.06], 60.0),
    peer_run(2, [1.01, 1.02, 1.03, 1.04, 1.01], 80.0),
]
CENTER = [peer_run(s, [1.3] * 5, 40.0, "center") for s in (0, 1, 2)]
# Multipoint-BAX at 10, 15, ..., 60: seed 0 within from 20; seed 1 within from 15 but out at 40 and from 45 on;
# seed 2 out until 55; seed 5 (not a peer seed) within from 10
BAX = [
    bax_run(0, [1.2, 1.1, 1.04, 1.03, 1.02, 1.02, 1.02, 1.01, 1.01, 1.01, 1.01], 100.0),
    bax_run(1, [1.2, 1.04, 1.03, 1.02, 1.02, 1.02, 1.07, 1.04, 1.03, 1.02, 1.01], 150.0),
    bax_run(2, [1.2, 1.1, 1.1, 1.1, 1.1, 1.1, 1.1, 1.1, 1.1, 1.04, 1.03], 200.0),
    bax_run(5, [1.01] * 11, 50.0),
]


def rows_by_label() -> dict[str, dict]:
    return {r["label"]: r for r in paper_outputs.side_by_side_rows(PEER + CENTER, BAX)}


def test_the_peer_rows_count_as_the_paper_table_counts():
    rows = rows_by_label()
    mean = rows[f"{paper_outputs.LABELS['xopt-bax']}, mean prediction"]
    # stays within 5% from 25, never, from 10: inverted-CDF quartiles of [10, 25, inf]
    assert mean["stay_5"] == [10.0, 25.0, math.inf]
    assert (mean["reached_5"], mean["n_seeds"], mean["budget"]) == (2, 3, 30)
    assert mean["final_ratio_median"] == 1.02
    # wall time over the 20 model-based measurements: 2, 3, 4 s
    assert mean["seconds_per_step"] == 3.0
    center = rows[f"{paper_outputs.LABELS['xopt-bax']}, solution centre"]
    assert center["stay_5"] == [math.inf] * 3 and center["reached_5"] == 0


def test_multipoint_bax_on_the_same_seeds_whole_and_cut_at_the_peer_budget():
    rows = rows_by_label()
    same = rows["Multipoint-BAX, the same seeds"]
    assert (same["n_seeds"], same["budget"]) == (3, 60)
    # from 20, from 45 (out at 40), from 55: all three in at the end
    assert same["stay_5"] == [20.0, 45.0, 55.0] and same["reached_5"] == 3
    assert same["seconds_per_step"] == 3.0  # 100, 150, 200 s over 50 model-based measurements
    cut = rows["Multipoint-BAX, the same seeds, cut at 30"]
    # to 30 only: seed 0 from 20, seed 1 from 15, seed 2 never
    assert cut["budget"] == 30 and cut["stay_5"] == [15.0, 20.0, math.inf] and cut["reached_5"] == 2
    assert cut["final_ratio_median"] == 1.02  # of 1.02, 1.02, 1.1
    assert cut["seconds_per_step"] == 3.0  # the whole runs' wall time over their whole budget, not over 30
    assert rows["Multipoint-BAX, all seeds"]["n_seeds"] == 4


def test_truncated_keeps_the_curve_up_to_the_budget():
    cut = paper_outputs.truncated(BAX[0], 32)
    assert cut["measurements"] == [10, 15, 20, 25, 30] and cut["ratio"] == BAX[0]["ratio"][:5]
    assert cut["spec"]["budget"] == 32 and BAX[0]["spec"]["budget"] == 60  # the run itself is unchanged


def test_peer_keys_are_the_paper_benchmarks_keys():
    for variant in (None, "center"):
        spec = paper.RunSpec(peers.PEER, PROBLEM, 0.1, 3, 60, variant=variant)
        assert peers.run_key(asdict(spec)) == spec.key


def test_table_only_merges_the_written_files_with_paper_json(tmp_path):
    peers.write_runs(peers.output_path(str(tmp_path), PROBLEM, 0.1), PEER + CENTER, {"budget": 30})
    (tmp_path / "paper.json").write_text(json.dumps({"runs": BAX}))
    assert peers.main(["--table-only", "--out", str(tmp_path)]) == 0
    table = (tmp_path / "peers_table.md").read_text()
    assert "Peer seeds: [0, 1, 2]" in table
    lines = [line for line in table.splitlines() if line.startswith(f"| {PROBLEM} |")]
    assert len(lines) == 5  # two peer rules, BAX on the same seeds, cut at 30, all seeds
    assert lines[0] == (
        f"| {PROBLEM} | 0.1 | {paper_outputs.LABELS['xopt-bax']}, mean prediction | 3 | 30 | "
        "25 [10, never] | 2/3 | 1.0200 | 3.00 |"
    )
    saved = json.loads(Path(peers.output_path(str(tmp_path), PROBLEM, 0.1)).read_text())
    assert saved["n_seeds"] == 3 and len(saved["runs"]) == 6


def test_the_environment_is_pinned():
    text = peers.stamp_text()
    assert "torch==2.13.0" in text and "xopt==3.2.2" in text and "bax-algorithms==0.1.4" in text


def test_resume_keeps_finished_runs_and_refuses_other_settings(tmp_path, monkeypatch, capsys):
    """``--resume`` runs only what is missing (here nothing: no peer environment is needed), a file that holds
    runs is refused without it, and a recorded run made with other settings is refused by name."""
    argv = ["--seeds", "3", "--budget", "30", "--problems", PROBLEM, "--out", str(tmp_path)]
    settings = peers.peer_settings(peers.build_specs(peers.parse(argv))[0])
    runs = [{**r, "spec": {**r["spec"], "bax": settings}} for r in PEER + CENTER]
    peers.write_runs(peers.output_path(str(tmp_path), PROBLEM, 0.1), runs, {"budget": 30})
    monkeypatch.setenv(peers.WORKER_ENV, "1")  # as if inside the peer's environment: nothing is installed
    assert peers.main([*argv, "--resume"]) == 0
    assert "0 runs (3 kept)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="already holds 6 runs: pass --resume"):
        peers.main(argv)
    with pytest.raises(SystemExit, match="run xopt-bax/emittance-lcls-sim/noise=0.1/seed=0 was made with other"):
        peers.main([*argv, "--resume", "--samples", "8"])
