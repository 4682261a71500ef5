"""Failed measurements in the recording, and serving on loopback only."""

from __future__ import annotations

import math
import socket
import time

import pytest
import torch
from rrd_helpers import read_jsonl, read_recording

from multipoint import Measurements
from multipoint.contract.registry import make_problem
from multipoint.contract.virtual import MinimiserConfig
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.record.store import RunRecord
from multipoint.views.monitor import RerunMonitor


class FlakyBeam:
    """The toy parabola, but the measurements at the given calls fail with a reason (as a lost beam would)."""

    def __init__(self, fail_at: set[int]):
        self.inner = make_problem("toy-parabola", scan_points=7, seed=1)
        self.fail_at, self.calls = fail_at, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def measure(self, points):
        res = self.inner.measure(points)
        i, self.calls = self.calls, self.calls + 1
        if i in self.fail_at:
            return Measurements(torch.full_like(res.values, float("nan")), ["beam lost: no signal on the wire"])
        return res


def test_failures_are_warnings_with_their_reason(tmp_path):
    problem = FlakyBeam({1})
    # three valid points are needed before the model: the run is all initial design plus the final estimate
    problem.inner.virtual_objective.minimiser = MinimiserConfig(n_candidates=32, n_starts=1, steps=2)
    config = BAXConfig(n_initial=3, n_samples=4, n_features=64, seed=2, model={"fit_maxiter": 30})
    bax = MultipointBAX.for_problem(problem.inner, config)
    rrd = tmp_path / "flaky.rrd"
    bax.run(problem, 4, sinks=[RunRecord(tmp_path), RerunMonitor(bax, path=rrd)])
    rec = read_recording(rrd)
    meas = read_jsonl(tmp_path / "measurements.jsonl")
    assert [m["reason"] for m in meas] == [None, "beam lost: no signal on the wire", None, None]
    values = [(s, row["Scalars:scalars"][0]) for s, row in rec["/measurements/values/size"] if s is not None]
    assert [s for s, _ in values] == [0, 1, 2, 3]
    assert math.isnan(values[1][1]) and meas[1]["values"]["size"] is None
    assert [v for s, v in values if s != 1] == [m["values"]["size"] for m in meas if m["step"] != 1]
    log = {s: row for s, row in rec["/measurements/log"]}
    assert log[1]["TextLog:level"] == ["WARN"]
    assert "FAILED: beam lost: no signal on the wire" in log[1]["TextLog:text"][0]
    assert {log[s]["TextLog:level"][0] for s in (0, 2, 3)} == {"INFO"}


def _listening(port: int) -> set[str]:
    """Local addresses listening on ``port`` (IPv4), from the kernel's socket table."""
    out = set()
    with open("/proc/net/tcp") as fh:
        for line in fh.readlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if int(p, 16) == port and state == "0A":  # 0A: LISTEN
                out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serving_binds_loopback_by_default():
    problem = make_problem("toy-parabola")
    bax = MultipointBAX.for_problem(problem, BAXConfig(n_samples=4, n_features=64))
    port = _free_port()
    mon = RerunMonitor(bax, serve_port=port)
    assert mon.url == f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        mon.on_start(dict(problem=problem.describe(), n_measurements=1, resumed_from=0))
        assert _listening(port) == {"127.0.0.1"}
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # a viewer could connect
    finally:
        mon.close()
    deadline = time.monotonic() + 5
    while _listening(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _listening(port), "the server outlived the monitor"


def test_a_monitor_needs_somewhere_to_send():
    bax = MultipointBAX.for_problem(make_problem("toy-parabola"))
    with pytest.raises(ValueError, match="recording path, a serve_port"):
        RerunMonitor(bax)
