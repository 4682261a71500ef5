"""Command line of the simulated injector IOC: ``multipoint emittance ioc --machine lcls [--port P]``.

Also runs as ``python -m multipoint_emittance.machine.ioc_cli``. Serves on 127.0.0.1 unless ``--bind``
names another address together with ``--allow-remote``. Prints ``READY <port>`` on stdout once listening,
and on stderr the Channel Access variables a client in another terminal needs to reach it.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from multipoint.views.addresses import client_address, is_loopback

from . import ca_env
from .config import ConfigError, available_machines, load_machine_config
from .faults import Faults


class CliError(ValueError):
    """A bad command-line value; the message names the option, the value and what was expected."""


def _positive(name: str, cast=float):
    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: expected a {cast.__name__}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: expected a value >= 0")
        return value

    return parse


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port={text!r}: expected an integer port") from None
    if not 1024 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"--port={text!r}: expected 1024..65535 (a non-default CA port)")
    return value


def configure_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the IOC's options to ``p``."""
    p.add_argument(
        "--machine", default="lcls", help=f"machine name ({', '.join(available_machines())}) or path to a machine YAML"
    )
    p.add_argument("--port", type=_port, default=6064, help="CA server port (default 6064, not the standard 5064)")
    p.add_argument("--repeater-port", type=_port, default=None, help="CA repeater port (default port + 1)")
    p.add_argument("--bind", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --bind address")
    p.add_argument("--put-log", default=None, help="append every put received as a JSON line to this file")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated noise")
    p.add_argument(
        "--backend",
        choices=("auto", "analytic", "simulator"),
        default="auto",
        help="beam physics: the injector simulator if available (auto), or the analytic beam",
    )
    t = p.add_argument_group("timing (override the machine's simulation section)")
    t.add_argument("--ramp-delay", type=_positive("--ramp-delay"), default=None, help="s before a readback moves")
    t.add_argument("--ramp-rate", type=_positive("--ramp-rate"), default=None, help="machine units per s")
    t.add_argument("--wire-scan-time", type=_positive("--wire-scan-time"), default=None, help="s per wire scan")
    t.add_argument("--frame-period", type=_positive("--frame-period"), default=None, help="s between camera frames")
    f = p.add_argument_group("faults (also switchable at run time: <fault_prefix>FAULT:<NAME> PVs)")
    f.add_argument("--fault-disconnect", metavar="PV", default="", help="this PV is not served")
    f.add_argument("--fault-stuck", metavar="MAGNET", default="", help="this magnet's readback never moves")
    f.add_argument("--fault-no-beam", action="store_true", help="no beam (rate and permit 0)")
    f.add_argument(
        "--fault-corrupt-images", metavar="N", type=int, default=0, help="the next N image reads get garbage (-1: all)"
    )
    f.add_argument(
        "--fault-wire-delay",
        metavar="S",
        type=_positive("--fault-wire-delay"),
        default=0.0,
        help="extra seconds per wire scan",
    )
    f.add_argument("--fault-wire-no-start", action="store_true", help="wire-scan requests are taken but no scan starts")
    return p


def build(args: argparse.Namespace, injector_class=None):
    """Validate ``args`` and build the :class:`~.ioc.SimulatedInjector` (raises ConfigError / CliError).

    ``injector_class``: a subclass to build instead (the EPICS base IOC's, :mod:`.softioc_ioc`)."""
    if not is_loopback(args.bind) and not args.allow_remote:
        raise CliError(
            f"--bind={args.bind!r}: expected a loopback address (127.0.0.1); "
            f"pass --allow-remote to serve on another interface"
        )
    overrides = {}
    for opt, key in (
        ("ramp_delay", "ramp_delay_s"),
        ("ramp_rate", "ramp_rate"),
        ("wire_scan_time", "wire_scan_s"),
        ("frame_period", "frame_period_s"),
    ):
        if getattr(args, opt) is not None:
            overrides[key] = getattr(args, opt)
    config = load_machine_config(args.machine, {"simulation": overrides} if overrides else None)
    if config.simulation is None:
        raise CliError(f"--machine={args.machine!r}: the configuration has no 'simulation' section")
    if args.fault_stuck and args.fault_stuck not in [m.name for m in config.magnets]:
        raise CliError(f"--fault-stuck={args.fault_stuck!r}: expected one of {[m.name for m in config.magnets]}")
    if args.fault_corrupt_images < -1:
        raise CliError(f"--fault-corrupt-images={args.fault_corrupt_images}: expected -1 (all) or a count >= 0")
    import torch

    from .backend import make_backend  # deferred: imports torch
    from .extras import require

    require("caproto")  # the server: the 'ioc' extra
    from .ioc import SimulatedInjector

    torch.set_num_threads(1)  # one small evaluation per readback change: threads only contend

    faults = Faults(
        disconnect=args.fault_disconnect,
        stuck=args.fault_stuck,
        no_beam=int(args.fault_no_beam),
        corrupt_images=args.fault_corrupt_images,
        wire_delay=args.fault_wire_delay,
        wire_no_start=int(args.fault_wire_no_start),
    )
    backends = {name: make_backend(config, name, args.backend) for name in config.diagnostics}
    cls = injector_class or SimulatedInjector
    return cls(config, backends, faults, put_log=args.put_log, seed=args.seed)


class BeaconNotice(logging.Filter):
    """caproto logs a traceback for each beacon that no CA repeater receives, as on a rehearsal machine where
    none runs: say so once, in one line, and drop the rest. Clients find the PVs by search without beacons."""

    def __init__(self, repeater_port: int):
        super().__init__()
        self.repeater_port, self.told = repeater_port, False

    def filter(self, record: logging.LogRecord) -> bool:
        if not str(record.msg).startswith("Failed to send beacon"):
            return True
        if not self.told:
            print(
                f"note: no CA repeater listens on port {self.repeater_port}, so beacons are dropped "
                "(harmless: clients find the PVs by search)",
                file=sys.stderr,
                flush=True,
            )
            self.told = True
        return False


def client_hint(port: int, repeater_port: int, address: str, machine: str) -> str:
    """The line that tells a user how to point a CA client (``multipoint run``, caget) at this IOC served on
    ``address``: for a wildcard (``0.0.0.0``), which no client can search, this host's own address."""
    env = " ".join(f"{k}={v}" for k, v in ca_env.client_env(port, repeater_port, client_address(address)).items())
    problem = (
        f"emittance-{machine}-machine"
        if machine in available_machines()
        else f"emittance-<lcls|facet2>-machine --option config={machine}"
    )
    return f"clients: {env} multipoint run {problem} ..."


def run(args: argparse.Namespace) -> int:
    """Entry point of the ``ioc`` command; returns the exit status."""
    try:
        injector = build(args)
    except (ConfigError, CliError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    repeater = args.repeater_port or args.port + 1
    ca_env.apply(ca_env.server_env(args.port, repeater, args.bind))
    logging.getLogger("caproto.ctx").addFilter(BeaconNotice(repeater))

    def ready(port: int) -> None:
        print(f"READY {port}", flush=True)
        print(client_hint(port, repeater, args.bind, args.machine), file=sys.stderr, flush=True)

    try:
        asyncio.run(injector.serve([args.bind], on_ready=ready))
    except KeyboardInterrupt:
        pass
    return 0


def add_ioc_command(subparsers) -> None:
    """Add the ``ioc`` command to an argparse ``subparsers`` object (the ``emittance`` group's)."""
    p = subparsers.add_parser(
        "ioc",
        help="serve a simulated injector over Channel Access (loopback)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    configure_parser(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    p = configure_parser(argparse.ArgumentParser(prog="multipoint-emittance-ioc", description=__doc__))
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
