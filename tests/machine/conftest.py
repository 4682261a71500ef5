"""Fixtures of the machine tests: simulated IOCs (see ``ioc_helpers``), and a client environment that
never touches the default Channel Access ports.

No CA repeater runs on the tests' private repeater ports, so libca may print "unable to contact CA
repeater after 50 tries" (outside a test's captured output when the suite runs in parallel). It is
harmless here: the repeater only relays server beacons, and no test depends on them.
"""

import pytest
from ioc_helpers import start_ioc, stop_ioc

from multipoint_emittance.machine import ca_env

# Before any CA use in this process: never the default ports, never anything but loopback.
ca_env.apply(ca_env.client_env(ca_env.free_port(), ca_env.free_port()))


@pytest.fixture(scope="session")
def lcls_ioc(tmp_path_factory):
    """The LCLS IOC shared by the tests that leave it as they found it."""
    ioc = start_ioc("lcls", tmp_path_factory.mktemp("ioc"))
    yield ioc
    stop_ioc(ioc)


@pytest.fixture
def own_lcls_ioc(tmp_path):
    """An LCLS IOC for one test (a disconnected channel would otherwise wait out pyepics' search back-off)."""
    ioc = start_ioc("lcls", tmp_path)
    yield ioc
    stop_ioc(ioc)
