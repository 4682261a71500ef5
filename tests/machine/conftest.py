"""Fixtures of the machine tests: simulated IOCs (see ``ioc_helpers``), and a client environment that
never touches the default Channel Access ports.

No CA repeater runs on the tests' private repeater ports, so libca may print "unable to contact CA
repeater after 50 tries" (outside a test's captured output when the suite runs in parallel). It is
harmless here: the repeater only relays server beacons, and no test depends on them.
"""

import pytest
from extras_helpers import require_extra
from ioc_helpers import SERVERS, client_config, start_ioc, stop_ioc, use_ioc
from multipoint_emittance.machine import ca_env

# Before any CA use in this process: never the default ports, never anything but loopback.
ca_env.apply(ca_env.client_env(ca_env.free_port(), ca_env.free_port()))


@pytest.fixture(scope="session")
def _lcls_caproto(tmp_path_factory):
    ioc = start_ioc("lcls", tmp_path_factory.mktemp("ioc"))
    yield ioc
    stop_ioc(ioc)


@pytest.fixture(scope="session")
def _lcls_softioc(tmp_path_factory):
    require_extra("softioc", "softioc")
    ioc = start_ioc("lcls", tmp_path_factory.mktemp("softioc"), server="softioc")
    yield ioc
    stop_ioc(ioc)


@pytest.fixture
def lcls_ioc(_lcls_caproto):
    """The LCLS IOC (caproto) shared by the tests that leave it as they found it."""
    use_ioc(_lcls_caproto)
    return _lcls_caproto


@pytest.fixture(params=SERVERS)
def lcls_server(request):
    """The shared LCLS IOC of each server in turn: caproto's and the EPICS base IOC (pythonSoftIOC)."""
    ioc = request.getfixturevalue(f"_lcls_{request.param}")
    use_ioc(ioc)
    return ioc


@pytest.fixture
def server_cfg(lcls_server):
    """The test configuration for a client of ``lcls_server`` (:func:`ioc_helpers.client_config`)."""
    return client_config(lcls_server)


@pytest.fixture
def own_lcls_ioc(tmp_path):
    """An LCLS IOC for one test (a disconnected channel would otherwise wait out pyepics' search back-off)."""
    ioc = start_ioc("lcls", tmp_path)
    yield ioc
    stop_ioc(ioc)
