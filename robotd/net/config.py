"""The ``net`` section: the peer links and the operator link."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from robotd.section import Section


class PeerAddress(Section):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    host: str
    port: int = Field(gt=0, lt=65536)


class OperatorAccess(Section):
    """An operator this robot takes commands from (``robotd station``) and its own key."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    key_file: Path
    """The operator's key (at least 16 bytes; not the fleet key), relative to state_dir
    unless absolute: whoever holds it can steer this robot."""


class OperatorLinkConfig(Section):
    """The robot's end of the operator link (robotd/net/operator_plugin.py)."""

    listen_host: str = "0.0.0.0"
    listen_port: int = Field(47200, gt=0, lt=65536)
    status_period_s: float = Field(0.25, gt=0.0)
    """How often a report (state, place on the circle, SLAM, merge, links, faults) goes out.
    What a watching station costs a simulated robot (bench/station.py, the robot's own count
    in ``ctl status``): 2.3–3.0 % of its CPU at 5 reports and 5 scans a second, 1.8–1.9 %
    at these defaults (4 and 2)."""
    scan_period_s: float = Field(0.5, gt=0.0)
    """How often a scan goes to a station that asked for scans (the latest one only, with a
    report: at most once per ``status_period_s``)."""
    max_clients: int = Field(4, gt=0)
    """Operator connections at once, authenticated or not."""
    handshake_timeout_s: float = Field(2.0, gt=0.0)
    write_timeout_s: float = Field(2.0, gt=0.0)
    """A station that does not take our bytes within this time is dropped (it redials)."""
    teleop_max_v: float = Field(0.3, gt=0.0)
    """Teleop speeds are clamped to these (and to the base's limits)."""
    teleop_max_omega: float = Field(1.0, gt=0.0)


_IP_LINK = re.compile(
    r"(?:tcp|udp|tls|quic|ws)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(?P<port>[0-9]{1,5})"
    r"(?:\?[^#]*)?(?:#.*)?"
)
_SOCKET_LINK = re.compile(r"unixsock-stream/[^?#]+(?:\?[^#]*)?(?:#.*)?")


def zenoh_endpoint(endpoint: str) -> str:
    """A Zenoh endpoint (``tcp/10.0.0.1:7447``, ``udp/[::1]:7447#iface=wlan0``, or
    ``unixsock-stream/<path>``), checked here because Zenoh parses endpoints only when the
    session opens: a typo would pass ``config check`` and crash the plugin at every start."""
    match = _IP_LINK.fullmatch(endpoint)
    if match is not None and int(match["port"]) <= 65535:
        return endpoint
    if _SOCKET_LINK.fullmatch(endpoint):
        return endpoint
    raise ValueError(
        f"{endpoint!r} is not an endpoint: <tcp|udp|tls|quic|ws>/<host>:<port 0-65535>"
        "[?<metadata>][#<config>], or unixsock-stream/<path>"
    )


Endpoint = Annotated[str, AfterValidator(zenoh_endpoint)]


class ZenohConfig(Section):
    """The Zenoh transport (``net.transport: zenoh``, robotd/net/zenoh.py, docs/fleet.md)."""

    mode: Literal["peer", "client"] = "peer"
    """``peer``: robots on one LAN find each other (multicast scouting) and talk directly;
    ``client``: each robot talks through the routers in ``connect`` (fleets across subnets)."""
    allow: list[str] = Field(default_factory=list)
    """Names (shell patterns, e.g. ``tb-*``) of the robots whose data we take: a robot that
    joins under a matching name needs no change on the others. Empty: no peers."""
    connect: list[Endpoint] = Field(default_factory=list)
    """Zenoh endpoints to dial (``tcp/10.0.0.1:7447``): the routers in client mode, or
    peers beyond multicast's reach in peer mode."""
    listen: list[Endpoint] = Field(default_factory=list)
    """Endpoints to listen on (peer mode; empty: Zenoh's default)."""
    scouting: bool = True
    """Multicast scouting in peer mode (off: only ``connect`` and gossip find peers)."""
    prefix: str = Field("robotd", pattern=r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")
    """Key expression prefix: fleets sharing a network keep to their own prefix."""

    @model_validator(mode="after")
    def _client_needs_a_router(self) -> ZenohConfig:
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one router in connect")
        return self


class NetConfig(Section):
    """Peer exchange (§3.2.3): over TCP, one authenticated link per ordered pair of robots;
    over Zenoh, pub/sub (``zenoh``); the operator link (``operators``, ``operator``)."""

    transport: Literal["tcp", "zenoh"] = "tcp"
    """``tcp``: the configured ``peers`` by address; ``zenoh``: the names in ``zenoh.allow``,
    found on the LAN or through routers (docs/fleet.md)."""
    zenoh: ZenohConfig = ZenohConfig()
    listen_host: str = "0.0.0.0"
    listen_port: int = Field(47100, gt=0, lt=65536)
    peers: list[PeerAddress] = Field(default_factory=list)
    key_file: Path | None = None
    """Fleet key for HMAC-SHA256 (at least 16 bytes); kept out of the YAML itself, in a
    file only its owner may read. Relative to state_dir unless absolute. Required as soon
    as ``peers`` is not empty, unless systemd hands the key over (``key_credential``)."""
    key_credential: str = Field("fleet.key", min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    """Name of the systemd credential holding the fleet key (``LoadCredential=NAME:PATH``);
    when ``$CREDENTIALS_DIRECTORY`` holds it, it is used instead of ``key_file``."""
    period_s: float = Field(2.0, gt=0.0)
    """How often the map goes to each peer at most (only when it changed)."""
    pose_period_s: float = Field(0.2, gt=0.0)
    """How often our state (centre, pose, depart point) goes to each peer, with our merge
    result when there is a new one: the controller's pace, so that peers' positions in the
    common frame are current (issue 18; the report used tf for this)."""
    max_frame_bytes: int = Field(4 * 1024 * 1024, gt=1024)
    """Largest frame accepted or sent; checked on the length prefix, before buffering."""
    max_entries: int = Field(64, gt=0)
    """Largest array or map inside a message (merge rotations, scores...)."""
    zlib_level: int = Field(6, ge=0, le=9)
    reconnect_min_s: float = Field(0.5, gt=0.0)
    reconnect_max_s: float = Field(10.0, gt=0.0)
    connect_timeout_s: float = Field(5.0, gt=0.0)
    handshake_timeout_s: float = Field(1.0, gt=0.0)
    """Time a new connection has to complete the challenge/hello exchange (a peer answers
    the challenge within a round trip; a client that does not is dropped)."""
    frame_timeout_s: float = Field(10.0, gt=0.0)
    """Once a frame's first byte arrived, the whole frame must follow within this time
    (slow-loris guard)."""
    silence_timeout_s: float = Field(10.0, gt=0.0)
    """An inbound link with no frame for this long is closed (the peer redials)."""
    write_timeout_s: float = Field(5.0, gt=0.0)
    """A peer that does not take our bytes within this time is dropped and redialled."""
    max_pending: int = Field(256, gt=0)
    """Inbound connections that have not authenticated yet, from all sources together
    (each costs a socket and a few kB while it has ``handshake_timeout_s``). Authenticated
    links do not count: there is one per configured peer."""
    max_pending_per_source: int = Field(128, gt=0)
    """...and from one source address. Strangers on a peer's own address (the sim's
    loopback fleet) cannot be told from it before its hello: slots enough for them all
    are what keeps it from being starved. A source at its limit replaces its oldest
    pending connection by its newest; when all are taken, a newcomer takes the oldest one
    of the source holding the most (see robotd/net/admission.py)."""
    listen_backlog: int = Field(1024, gt=0)
    """The kernel's queue of connections not accepted yet: a flood must not fill it before
    a peer's connection is looked at."""
    operators: list[OperatorAccess] = Field(default_factory=list)
    """Operators (stations) this robot accepts commands from; none: no operator link."""
    operator: OperatorLinkConfig = OperatorLinkConfig()

    @model_validator(mode="after")
    def _backoff_order(self) -> NetConfig:
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be at least reconnect_min_s")
        names = [o.name for o in self.operators]
        if len(set(names)) != len(names):
            raise ValueError("operators lists an operator twice")
        return self
