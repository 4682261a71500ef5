"""Network addresses as people and clients need them: loopback or not, ``host:port`` spelt right for IPv6, and
the address other hosts reach this one at when a server listens on every interface (``0.0.0.0``, ``::``)."""

from __future__ import annotations

import ipaddress
import socket


def is_loopback(address: str) -> bool:
    """True for a loopback IP address (127.0.0.0/8 or ::1)."""
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


def is_wildcard(address: str) -> bool:
    """True for ``0.0.0.0`` or ``::``: listening there means every interface of this host."""
    try:
        return ipaddress.ip_address(address).is_unspecified
    except ValueError:
        return False


def host_port(address: str, port: int) -> str:
    """``127.0.0.1:9876``, or ``[::]:9876`` for an IPv6 address (as URLs write it, RFC 3986)."""
    return f"[{address}]:{port}" if ":" in address else f"{address}:{port}"


def local_address(bind: str) -> str:
    """The address a client on this host connects to for a server bound to ``bind`` (loopback for a wildcard)."""
    if is_wildcard(bind):
        return "::1" if ":" in bind else "127.0.0.1"
    return bind


def this_host_address(ipv6: bool = False) -> str:
    """The address other hosts reach this one at: the source address of this host's default route, else its
    name. Found by "connecting" a UDP socket to a documentation address (RFC 5737, RFC 3849): no packet is sent.
    """
    family, probe = (socket.AF_INET6, "2001:db8::1") if ipv6 else (socket.AF_INET, "192.0.2.1")
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect((probe, 9))
            address = s.getsockname()[0]
    except OSError:
        return socket.gethostname()
    ip = ipaddress.ip_address(address)
    return socket.gethostname() if ip.is_unspecified or ip.is_loopback else address


def client_address(bind: str) -> str:
    """The address to give clients on other hosts for a server bound to ``bind``: ``bind`` itself, or for a
    wildcard this host's own address (no client can connect to ``0.0.0.0``)."""
    return this_host_address(ipv6=":" in bind) if is_wildcard(bind) else bind
