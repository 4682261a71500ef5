"""A short toy run through the CLI with the monitor on, shared by the monitor tests."""

from __future__ import annotations

import pytest
from rrd_helpers import FAST_CONFIG, N_MEASUREMENTS


@pytest.fixture(scope="session")
def recorded_run(tmp_path_factory):
    """``multipoint run toy-parabola ... --rerun`` in this process: (run dir, recording path, exit code)."""
    import yaml

    from multipoint.cli.main import main

    base = tmp_path_factory.mktemp("monitored")
    cfg = base / "fast.yaml"
    cfg.write_text(yaml.safe_dump(FAST_CONFIG))
    run_dir, rrd = base / "run", base / "rec" / "run.rrd"
    rc = main(
        [
            "run",
            "toy-parabola",
            "--measurements",
            str(N_MEASUREMENTS),
            "--config",
            str(cfg),
            "--out",
            str(run_dir),
            "--rerun",
            str(rrd),
            "--quiet",
        ]
    )
    return run_dir, rrd, rc
