"""The core install needs neither the EPICS client nor the IOC's server: each is an extra, named when missing."""

import subprocess
import sys
import textwrap

BLOCK = """
import sys
sys.modules["epics"] = None  # as if pyepics were not installed
sys.modules["caproto"] = None  # and caproto
"""


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", BLOCK + textwrap.dedent(code)], capture_output=True, text=True, timeout=300
    )


def test_problems_and_simulators_run_without_the_machine_extras():
    out = _run("""
        from multipoint.cli.main import main
        assert main(["problems"]) == 0
        from multipoint.contract.registry import make_problem
        p = make_problem("emittance-lcls-sim")
        import torch
        print(p.measure(p.domain.random(2, generator=torch.Generator().manual_seed(0))).values.shape)
    """)
    assert out.returncode == 0, out.stderr
    assert "emittance-lcls-machine" in out.stdout and "torch.Size([2, 2])" in out.stdout


def test_the_machine_adapter_names_the_extra_it_needs():
    out = _run("""
        from multipoint_emittance.machine.epics_io import EpicsIO
        try:
            EpicsIO(sink=lambda event: None)
        except ModuleNotFoundError as e:
            print(e)
    """)
    assert out.returncode == 0, out.stderr
    assert (
        "pyepics is not installed; it comes with the 'machine' extra: pip install 'multipoint-bax[machine]'"
        in out.stdout
    )
