"""Helpers of the monitor tests: the fast run settings and a reader of rerun recordings."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

# small enough for seconds per step on a shared machine; 3 model-based steps after 4 random points
FAST_CONFIG = {
    "bax": {
        "n_initial": 4,
        "n_samples": 8,
        "n_features": 256,
        "seed": 3,
        "model": {"fit_maxiter": 60},
        "acquisition": {"n_candidates": 128, "n_starts": 2, "steps": 3},
    },
    "problem": {"scan_points": 7, "seed": 5},
}
N_MEASUREMENTS = 7


def read_recording(path: Path) -> dict[str, list[tuple[int | None, dict]]]:
    """Every logged row of an ``.rrd`` file: entity path -> [(step or None if static, {column: value})]."""
    import rerun as rr

    out: dict[str, list] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]  # component columns ("Scalars:scalars")
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else [None] * batch.num_rows
        cols = {n: batch.column(n).to_pylist() for n in names}
        for i in range(batch.num_rows):
            out[chunk.entity_path].append((steps[i], {n: cols[n][i] for n in names}))
    for rows in out.values():
        rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return dict(out)


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]
