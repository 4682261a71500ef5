"""Fixtures of the emittance tests: the WS02 beamline and its optics."""

import pytest
from multipoint_emittance.beamline import load_beamline


@pytest.fixture
def ws02():
    return load_beamline("lcls-ws02")


@pytest.fixture
def optics(ws02):
    return ws02.optics()
