"""Traffic on the circles: when a robot waits for another (issue 15; the report's §3.4
leaves high-level planning to future work).

The robots exchange nothing for this but where they are: every ``net.period_s`` a peer's
pose in its own centre frame (PEER_STATE), which the merge in use turns into ours (the same
placement as ``center/<peer>`` in robotd/center/). From that alone each robot decides for
itself, with these rules (all distances between robot centres):

1. **Lanes.** Two robots share a lane when their distances to the centre differ by less
   than ``lane`` = flank_range + robot_radius + margin: any closer side by side and the
   lidar guard's flank check of one of them would stop it (§3.2.2, Fig. 3.7).
2. **Following.** Along a lane a robot keeps ``spacing`` of arc behind the robot ahead of it:
   |v| ≤ follow_gain·(gap − spacing), and it waits (v = 0, WAITING) when there is no room
   left. It never detours around a robot that moves; the robot ahead never waits for it.
3. **Joining a lane** (a radius change: a detour leaving or coming back, a goal on another
   circle): a robot stops ``lane`` short of the radius of any peer within ``spacing`` of arc
   of its radial path, i.e. before it is in that peer's lane, so the robots on a lane have
   the right of way and never wait for one that joins. Once in a peer's lane (the peer came
   along after it joined), it carries on: rule 2 makes the peer wait if it is in its way.
4. **Stale positions.** A report is ``age`` seconds old. A peer that was coming towards us
   may be ``age`` × its approach speed closer than it said, so each clearance grows by that
   (the approach speed is its velocity between its last two reports, projected on the line
   to us). A peer moving away or standing still is at or beyond where it said: no widening,
   so followers keep their spacing at the report rate.
5. **Parked and unknown peers.** A peer that has not moved for ``parked_s`` (it finished, gave
   up, or waits for something that does not move) stops counting: it is an obstacle like a
   chair, the guards stop the robot and the planner detours around it. Unmerged peers and
   peers silent for ``peer_timeout_s`` are unknown obstacles: only the guards see them.
6. **Mutual waits.** Two robots coming at each other (on a lane, a goal the shorter way
   round; or two radius changes) would wait for each other forever. A robot checks whether
   the peer it waits for, moving the way it last moved, would wait for it by these rules;
   if so, the one whose name sorts later gives way (BLOCKED: its planner detours, or passes
   on further along a detour), the other waits.

Why this cannot deadlock. A wait points from a robot to one ahead of it on its own lane
(2), or from a robot joining a lane to one on it (3), and a joining robot stays
``JOIN_MARGIN`` outside the lane, so nobody on a lane waits for it. A ring of waits on one
lane of N robots needs every gap below the spacing, i.e. N·spacing ≥ 2πd; the spacing used
is at most 3/4 of 2πd/N. A chain of waits ends at a robot that moves, or at one parked for
``parked_s``, which then stops counting (5); a pair waiting for each other is broken by
name (6). Collisions are not this module's job: the guards and the bumper still stop the
robot whatever the traffic says.

Pure: times and positions come in as arguments; :class:`robotd.nav.plugin.NavPlugin` feeds
it from PEER_STATE and MERGE.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from robotd.arrays import FloatArray
from robotd.frames import wrap_angle
from robotd.nav.config import NavConfig

SHARE_OF_CIRCLE = 0.75
"""The spacing on a lane of N robots is at most this share of 2πd/N (no ring of waits)."""
VELOCITY_GAP_S = 10.0
"""Two reports farther apart than this say nothing about a velocity."""
JOIN_MARGIN = 0.1
"""A robot joining a lane stops this much further out than the lane's half-width, so that
position errors cannot put it inside the lane of the robot it waits for (rule 3)."""
EXPLAIN_SLACK = 0.1
"""Metres beyond a peer's body within which its returns are its own (SLAM, merge error)."""


@dataclass(frozen=True, slots=True)
class TrafficParams:
    spacing: float
    lane: float
    follow_gain: float
    peer_timeout_s: float
    parked_s: float
    still_m: float
    body: float
    """A robot's radius: its returns lie within this of its centre."""

    @classmethod
    def from_config(cls, nav: NavConfig) -> TrafficParams:
        t, g = nav.traffic, nav.guards
        return cls(
            spacing=t.spacing,
            lane=g.flank_range + g.robot_radius + g.margin,
            follow_gain=t.follow_gain,
            peer_timeout_s=t.peer_timeout_s,
            parked_s=t.parked_s,
            still_m=t.still_m,
            body=g.robot_radius,
        )


@dataclass
class PeerTrack:
    """One peer's reports, in its own centre frame: where, how fast, since when still."""

    received: float
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    heading: tuple[float, float] | None = None
    """Unit vector of its last motion between two reports (kept while it stands still)."""
    still_since: float = 0.0
    anchor: tuple[float, float] = (0.0, 0.0)
    """Where it stands since ``still_since``."""

    @classmethod
    def first(cls, received: float, x: float, y: float) -> PeerTrack:
        return cls(received, x, y, still_since=received, anchor=(x, y))

    def report(self, received: float, x: float, y: float, still_m: float) -> None:
        """A new report (its arrival time on our clock); older or repeated ones are ignored."""
        dt = received - self.received
        if dt <= 0.0:
            return
        dx, dy = x - self.x, y - self.y
        self.vx, self.vy = (dx / dt, dy / dt) if dt <= VELOCITY_GAP_S else (0.0, 0.0)
        step = math.hypot(dx, dy)
        if step > still_m:
            self.heading = (dx / step, dy / step)
        if math.hypot(x - self.anchor[0], y - self.anchor[1]) > still_m:
            self.anchor, self.still_since = (x, y), received
        self.received, self.x, self.y = received, x, y

    def fix(self, name: str, now: float, rotation: float) -> PeerFix:
        """Where it is in our centre frame, given the merge's rotation of its frame."""
        c, s = math.cos(rotation), math.sin(rotation)

        def rotate(ax: float, ay: float) -> tuple[float, float]:
            return c * ax - s * ay, s * ax + c * ay

        x, y = rotate(self.x, self.y)
        vx, vy = rotate(self.vx, self.vy)
        heading = rotate(*self.heading) if self.heading is not None else None
        return PeerFix(name, x, y, vx, vy, heading, now - self.received, now - self.still_since)


@dataclass(frozen=True, slots=True)
class PeerFix:
    """A merged peer in our centre frame, as of its last report ``age`` seconds ago."""

    name: str
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    heading: tuple[float, float] | None = None
    age: float = 0.0
    still_s: float = 0.0

    def approach(self, x: float, y: float) -> float:
        """Its speed towards the point (x, y) when it last reported, m/s (≥ 0)."""
        dx, dy = x - self.x, y - self.y
        dist = math.hypot(dx, dy)
        if dist < 1e-9:
            return math.hypot(self.vx, self.vy)
        return max(0.0, (self.vx * dx + self.vy * dy) / dist)


@dataclass(frozen=True, slots=True)
class Motion:
    """What this robot is about to do, in the centre frame: along its circle (``radial``
    False; ``direction`` +1 counter-clockwise) or a radius change (``direction`` +1
    outwards); ``rest`` metres still to go (arc, or radial distance)."""

    x: float
    y: float
    radial: bool
    direction: int
    rest: float

    def unit(self) -> tuple[float, float]:
        """The direction of travel."""
        phi = math.atan2(self.y, self.x)
        if self.radial:
            return self.direction * math.cos(phi), self.direction * math.sin(phi)
        return -self.direction * math.sin(phi), self.direction * math.cos(phi)


@dataclass(frozen=True, slots=True)
class Yield:
    """The traffic's say on this period: a cap on |v| (inf: none, 0: wait) because of
    ``peer``; ``give_way`` when this robot is the one to leave the lane (rule 6)."""

    limit: float = math.inf
    peer: str = ""
    give_way: bool = False


FREE = Yield()


def counted(peers: Iterable[PeerFix], params: TrafficParams) -> list[PeerFix]:
    """The peers traffic counts: fresh and not parked (rule 5)."""
    return [p for p in peers if p.age <= params.peer_timeout_s and p.still_s < params.parked_s]


def lane_spacing(d: float, n_on_lane: int, params: TrafficParams) -> float:
    """The spacing on a lane of radius d shared by n robots (no ring of waits can close)."""
    return min(params.spacing, SHARE_OF_CIRCLE * 2.0 * math.pi * d / max(1, n_on_lane))


def yield_to(me: Motion, peers: Iterable[PeerFix], params: TrafficParams, own: str) -> Yield:
    """How this robot must yield to its peers for ``me`` (rules 1-4 and 6; pass only
    :func:`counted` peers)."""
    d_me = math.hypot(me.x, me.y)
    phi_me = math.atan2(me.y, me.x)
    peers = list(peers)
    on_lane = sum(1 for p in peers if abs(math.hypot(p.x, p.y) - d_me) < params.lane)
    spacing = lane_spacing(d_me, 1 + on_lane, params)
    best = FREE
    for peer in peers:
        d_p = math.hypot(peer.x, peer.y)
        dphi = wrap_angle(math.atan2(peer.y, peer.x) - phi_me)
        widen = peer.age * peer.approach(me.x, me.y)
        if me.radial:
            ahead = (d_p - d_me) * me.direction
            if ahead <= 0.0 or d_p * abs(dphi) >= spacing + widen:
                continue
            if ahead < params.lane:
                continue  # already in its lane: it waits for us if we are in its way (2)
            room = ahead - params.lane - JOIN_MARGIN - widen
        else:
            if abs(d_p - d_me) >= params.lane + widen:
                continue
            ahead = d_me * dphi * me.direction
            if ahead <= 0.0:
                continue
            room = ahead - spacing - widen
        if room > me.rest:
            continue  # the goal comes first
        limit = max(0.0, params.follow_gain * room)
        if limit < best.limit:
            way = limit == 0.0 and gives_way(me, peer, params, own)
            best = Yield(limit, peer.name, way)
    return best


def motion_from_heading(peer: PeerFix) -> Motion | None:
    """What a peer is doing, guessed from the direction it last moved in: along its circle
    or a radius change, whichever that direction is closer to (None if it never moved)."""
    if peer.heading is None:
        return None
    hx, hy = peer.heading
    phi = math.atan2(peer.y, peer.x)
    radial = hx * math.cos(phi) + hy * math.sin(phi)
    along = -hx * math.sin(phi) + hy * math.cos(phi)
    if abs(radial) >= abs(along):
        return Motion(peer.x, peer.y, True, 1 if radial > 0.0 else -1, math.inf)
    return Motion(peer.x, peer.y, False, 1 if along > 0.0 else -1, math.inf)


def gives_way(me: Motion, peer: PeerFix, params: TrafficParams, own: str) -> bool:
    """Rule 6: the peer waits for us as we wait for it (by these rules, from where it is
    and the way it last moved), and our name sorts after its name: we leave."""
    if own <= peer.name:
        return False
    theirs = motion_from_heading(peer)
    if theirs is None:
        return False
    us = PeerFix(own, me.x, me.y, heading=me.unit())
    return yield_to(theirs, [us], params, peer.name).limit == 0.0


def explains(points: FloatArray, peers: Iterable[PeerFix], params: TrafficParams) -> str:
    """The peer that explains what the lidar guard saw, or "": every return it counted
    (``points``, (N, 2) in the centre frame) lies on a counted peer, within its body plus
    the way it may have gone since its report (its speed × the report's age). One return
    on anything else, and it is an obstacle."""
    peers = list(peers)
    if len(points) == 0 or not peers:
        return ""
    centres = np.array([(p.x, p.y) for p in peers])
    reach = np.array([params.body + EXPLAIN_SLACK + p.age * math.hypot(p.vx, p.vy) for p in peers])
    dist = np.hypot(
        points[:, None, 0] - centres[None, :, 0], points[:, None, 1] - centres[None, :, 1]
    )
    on = dist <= reach[None, :]
    if not bool(np.all(on.any(axis=1))):
        return ""
    counts = on.sum(axis=0)
    return peers[int(np.argmax(counts))].name
