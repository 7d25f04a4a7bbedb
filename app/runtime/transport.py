"""Zenoh session factory: loopback-only by default, explicit endpoints for several machines.

A Zenoh session opened from the library defaults listens on every interface and scouts by
UDP multicast; a handover node must not expose itself on the lab network unless asked.
So :func:`zenoh_config` always overrides, on ``zenoh.Config()``, every setting that opens
a socket: the mode, the listen and connect endpoints and both scouting switches.

Defaults (``TransportConfig()``): peer mode, listening on ``tcp/127.0.0.1:0``, multicast
scouting off, gossip scouting on. Port 0 lets the OS pick, so any number of nodes on one
host can share the defaults without clashing; the one node that others join (the
supervisor) is given a fixed ``listen`` port and the rest ``connect`` to it. Gossip only
travels over sessions already open and tells peers about each other's (loopback) listeners,
which completes the peer mesh: in Zenoh's peer-to-peer routing a peer does not forward
between two others, so without gossip, nodes joined to a common hub would not hear each other.

Over several machines, either list explicit ``listen``/``connect`` endpoints in peer mode, or
run ``mode='client'`` against a Zenoh router (a client only connects, so ``listen=()``).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import re
import socket
from typing import Literal

import zenoh

from app.runtime.messages import topics

_ENDPOINT = re.compile(
    r"(?:tcp|udp|tls|quic)/(?P<host>\[[^\]/]+\]|[A-Za-z0-9.-]+):(?P<port>\d{1,5})(?:[?#].*)?"
)


def check_endpoint(endpoint: str, *, connect: bool = False) -> str:
    """Raise ValueError unless ``endpoint`` reads ``<tcp|udp|tls|quic>/<host>:<port>``
    (IPv6 hosts in brackets, optional Zenoh ``?metadata`` / ``#config`` suffix); a connect
    endpoint needs a real port. Catches typos before Zenoh retries a bad address forever."""
    m = _ENDPOINT.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ValueError(
            f"endpoint {endpoint!r} is not <tcp|udp|tls|quic>/<host>:<port>, "
            "e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447"
        )
    host, port = m["host"], int(m["port"])
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"endpoint {endpoint!r}: {host} is not an IPv6 address") from None
    if port > 65535:
        raise ValueError(f"endpoint {endpoint!r}: port {port} is out of range")
    if connect and port == 0:
        raise ValueError(f"endpoint {endpoint!r}: connecting needs a port other than 0")
    return endpoint


@dataclasses.dataclass(frozen=True)
class TransportConfig:
    """How a node joins the Zenoh network; the defaults keep it on this host's loopback."""

    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    namespace: str = "default"

    def __post_init__(self):
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode {self.mode!r} must be 'peer' or 'client'")
        for name in ("listen", "connect"):
            endpoints = getattr(self, name)
            if isinstance(endpoints, str):
                raise ValueError(f"{name} must be a tuple of endpoints, not the string {endpoints!r}")
            for e in endpoints:
                check_endpoint(e, connect=name == "connect")
        if self.mode == "client":
            if self.listen:
                raise ValueError("a client does not listen: set listen=() with mode='client'")
            if not self.connect:
                raise ValueError("mode='client' needs the router's endpoint in connect")
        topics.key(self.namespace, topics.NODE)  # validates the namespace


def zenoh_config(config: TransportConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``config``, with no socket-opening setting left at Zenoh's
    default."""
    z = zenoh.Config()
    z.insert_json5("mode", json.dumps(config.mode))
    z.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
    z.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
    z.insert_json5("scouting/multicast/enabled", json.dumps(config.multicast_scouting))
    z.insert_json5("scouting/gossip/enabled", json.dumps(config.gossip_scouting))
    return z


def open_session(config: TransportConfig) -> zenoh.Session:
    """Open a session; in client mode, fails (``zenoh.ZError``) if no router answers.
    A peer returns at once and keeps retrying its ``connect`` endpoints in the background,
    so nodes may start in any order."""
    return zenoh.open(zenoh_config(config))


def declare_liveliness(session: zenoh.Session, namespace: str, node_name: str) -> zenoh.LivelinessToken:
    """Announce the node at ``handover/<namespace>/node/<node_name>`` for as long as the
    token or the session lives; a supervisor sees it vanish when the process dies."""
    return session.liveliness().declare_token(topics.node_key(namespace, node_name))


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the OS picks it), for a session of its own."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
