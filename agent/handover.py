"""Hand-over without calibration: where views overlap, routes over the overlap graph, who drives.

No agent knows where its camera is. Two agents learn that their views overlap from moments when both
detect the same robot at once; the pair of pixel positions is a *gate* (``protocol.messages.Gate``):
a target in one image that the other agent sees too. Everything here is pure bookkeeping over
detections and reports (no I/O, no threads, no clocks of its own: times are the world's seconds
carried by ``Detection.t`` / ``GateReport.t``):

- ``GateTracker``: one agent's memory of simultaneous sightings, per peer; its representative gate
  and the ``GateReport`` it publishes.
- ``OverlapGraph``: every agent's reports merged into an undirected graph; shortest routes.
- ``preference_key`` / ``preferred`` / ``should_hand_off`` / ``route_hand_off_due``: who should
  hold the robot.

Hysteresis, as the caller applies it (an agent process holding the robot's lease):

1. A holder keeps control while it sees the robot. Nobody claims a robot its holder still sees.
2. Practice (no goal): the holder offers a hand-off only between episodes, and only to an agent
   that sees the robot at least ``margin`` zones more inner: ``should_hand_off(own, other, 1)``.
   With margin >= 1 two agents seeing the robot in the same zone never swap back and forth.
3. Route (a goal in some agent's image, reached over ``OverlapGraph.route``): the holder drives to
   its gate towards the next agent on the route (``OverlapGraph.gate``) and hands off when the
   robot reaches it (d <= the success distance, ``StateConfig.d_edges_px[0]``) or as soon as the
   next agent already sees the robot at a zone <= that gate's ``peer_zone``
   (``route_hand_off_due``). Ownership only moves forward along the route (to a lower rank), so
   the hand-off cannot oscillate.
4. Lost robot (the holder no longer sees it): any agent that sees it may claim once the lease
   lapses; among several, ``preferred`` decides (each agent evaluates the same total order on the
   same detections, so they agree without talking).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from protocol.messages import Detection, Gate, GateReport

__all__ = ["GateSample", "GateTracker", "OverlapGraph", "preference_key", "preferred", "route_ranks",
           "should_hand_off", "route_hand_off_due"]

DEFAULT_ZONE_EDGES = (10.0, 40.0, 100.0, 160.0, 210.0, 240.0)  # SPEC's zones Z1..Z5 (agent.state)
MAX_GATES = 64  # GateReport.gates holds at most this many


def _zone(r: float, edges: tuple[float, ...]) -> int:
    n = sum(1 for e in edges if r > e)
    return min(max(n - 1, 0), len(edges) - 2)


@dataclass(frozen=True)
class GateSample:
    """One simultaneous sighting: the robot at (u, v) in my image and (peer_u, peer_v) in the peer's."""

    u: float
    v: float
    zone: int
    peer_u: float
    peer_v: float
    peer_zone: int
    t: float


class GateTracker:
    """One agent's simultaneous sightings with every peer.

    A sample is recorded whenever the latest detection of a robot by me and the latest detection of
    the same robot by a peer are both seen with confidence >= ``min_confidence`` and their times
    (world seconds) differ by at most ``window_s``. A pair of detections is recorded once; a sample
    within ``min_separation_px`` of a stored one in both images is a near-duplicate and skipped, and
    so is one within ``peer_separation_px`` of a stored one in the peer's image alone: a peer that
    says the robot stood still while it moved in my image adds nothing to the gate (a rogue that
    sends one fake position whenever I see the robot cannot grow a gate that way; 0: off).
    At most ``max_samples`` are kept per peer: beyond that, of the closest pair of samples the less
    deep one is dropped, so the kept set stays spread out and the deepest sample is never dropped.

    Depth of a sample: its distance to the nearest edge of the usable ring in the worse of the two
    images, min over both images of min(rim_px - r, r - clear_px), r = |(u, v) - (cx, cy)|. The
    inner edge ``clear_px`` defaults to 40 px, the outer edge of Z1: a gate is used as a target, and
    targets lie in Z2..Z5, clear of the blind disc and the tripod.
    """

    def __init__(self, me: str, window_s: float = 0.06, min_confidence: float = 0.5,
                 max_samples: int = 256, min_separation_px: float = 3.0, peer_separation_px: float = 0.0,
                 cx: float = 320.0,
                 cy: float = 240.0, rim_px: float = 240.0, clear_px: float = 40.0,
                 zone_edges_px: tuple[float, ...] = DEFAULT_ZONE_EDGES):
        if not window_s >= 0:
            raise ValueError(f"handover.window_s: must be >= 0, got {window_s!r}")
        if not 0 <= min_confidence <= 1:
            raise ValueError(f"handover.min_confidence: must be in [0, 1], got {min_confidence!r}")
        if not (isinstance(max_samples, int) and max_samples >= 2):
            raise ValueError(f"handover.max_samples: must be an integer >= 2, got {max_samples!r}")
        if not min_separation_px >= 0:
            raise ValueError(f"handover.min_separation_px: must be >= 0, got {min_separation_px!r}")
        if not peer_separation_px >= 0:
            raise ValueError(f"handover.peer_separation_px: must be >= 0, got {peer_separation_px!r}")
        if not 0 <= clear_px < rim_px:
            raise ValueError(f"handover.clear_px: must be in [0, rim_px), got {clear_px!r}")
        self.me = me
        self.window_s = float(window_s)
        self.min_confidence = float(min_confidence)
        self.max_samples = int(max_samples)
        self.min_separation_px = float(min_separation_px)
        self.peer_separation_px = float(peer_separation_px)
        self.cx, self.cy = float(cx), float(cy)
        self.rim_px, self.clear_px = float(rim_px), float(clear_px)
        self.zone_edges_px = tuple(float(e) for e in zone_edges_px)
        self._own: dict[str, Detection] = {}  # robot -> my latest detection
        self._peer: dict[tuple[str, str], Detection] = {}  # (peer, robot) -> its latest detection
        self._samples: dict[str, list[GateSample]] = {}
        self._count: dict[str, int] = {}  # distinct samples ever recorded per peer
        self._paired: dict[tuple[str, str], tuple[int, int]] = {}  # (peer, robot) -> (my seq, peer seq)
        self.paired = 0  # simultaneous sightings seen (duplicates included)
        self.duplicates = 0

    # --- input --------------------------------------------------------------------------------------
    def _usable(self, det: Detection) -> bool:
        return det.seen and det.confidence >= self.min_confidence

    def _zone_of(self, det: Detection) -> int:
        if det.zone >= 0:
            return det.zone
        return _zone(math.hypot(det.u - self.cx, det.v - self.cy), self.zone_edges_px)

    def on_own(self, det: Detection) -> bool:
        """My own detection. Returns True if it made a new gate sample with some peer."""
        if det.agent != self.me:
            raise ValueError(f"on_own: detection from {det.agent!r}, this tracker is {self.me!r}")
        self._own[det.robot] = det
        made = False
        for (peer, robot), other in sorted(self._peer.items()):
            if robot == det.robot:
                made = self._try_pair(peer, det, other) or made
        return made

    def on_peer(self, det: Detection) -> bool:
        """A peer's detection (as received). Returns True if it made a new gate sample."""
        if det.agent == self.me:
            return False
        key = (det.agent, det.robot)
        old = self._peer.get(key)
        if old is not None and old.t > det.t:
            return False  # out of order: keep the latest
        self._peer[key] = det
        mine = self._own.get(det.robot)
        return mine is not None and self._try_pair(det.agent, mine, det)

    def _try_pair(self, peer: str, mine: Detection, other: Detection) -> bool:
        if not (self._usable(mine) and self._usable(other)) or abs(mine.t - other.t) > self.window_s:
            return False
        key = (peer, mine.robot)
        ident = (mine.seq, other.seq)
        if self._paired.get(key) == ident:
            return False
        self._paired[key] = ident
        self.paired += 1
        sample = GateSample(float(mine.u), float(mine.v), self._zone_of(mine), float(other.u),
                            float(other.v), self._zone_of(other), max(mine.t, other.t))
        samples = self._samples.setdefault(peer, [])
        sep, peer_sep = self.min_separation_px, self.peer_separation_px
        for s in samples:
            peer_d = math.hypot(s.peer_u - sample.peer_u, s.peer_v - sample.peer_v)
            if peer_d < peer_sep or (math.hypot(s.u - sample.u, s.v - sample.v) < sep and peer_d < sep):
                self.duplicates += 1
                return False
        samples.append(sample)
        self._count[peer] = self._count.get(peer, 0) + 1
        if len(samples) > self.max_samples:
            self._thin(samples)
        return True

    def _thin(self, samples: list[GateSample]) -> None:
        """Drop one sample: of the closest pair (distance = the larger of the two image
        displacements), the less deep one (the older one on a tie)."""
        a = np.array([(s.u, s.v, s.peer_u, s.peer_v) for s in samples])
        mine = np.hypot(a[:, None, 0] - a[None, :, 0], a[:, None, 1] - a[None, :, 1])
        theirs = np.hypot(a[:, None, 2] - a[None, :, 2], a[:, None, 3] - a[None, :, 3])
        dist = np.maximum(mine, theirs)
        np.fill_diagonal(dist, np.inf)
        i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
        i, j = min(i, j), max(i, j)
        drop = j if self.depth(samples[j]) < self.depth(samples[i]) else i
        del samples[drop]

    def forget(self, peer: str) -> None:
        """A peer left: drop what it said and what we saw together."""
        self._samples.pop(peer, None)
        self._count.pop(peer, None)
        for key in [k for k in self._peer if k[0] == peer]:
            del self._peer[key]
        for key in [k for k in self._paired if k[0] == peer]:
            del self._paired[key]

    # --- output ---------------------------------------------------------------------------------------
    def depth(self, s: GateSample) -> float:
        r_me = math.hypot(s.u - self.cx, s.v - self.cy)
        r_peer = math.hypot(s.peer_u - self.cx, s.peer_v - self.cy)
        return min(self.rim_px - r_me, self.rim_px - r_peer, r_me - self.clear_px, r_peer - self.clear_px)

    def samples(self, peer: str) -> list[GateSample]:
        return list(self._samples.get(peer, ()))

    def peers(self) -> list[str]:
        return sorted(p for p, s in self._samples.items() if s)

    def gate_to(self, peer: str) -> Gate | None:
        """The representative gate towards ``peer``: its deepest sample (the earliest on a tie),
        ``samples`` = distinct sightings recorded. None before any sample."""
        samples = self._samples.get(peer)
        if not samples:
            return None
        best = max(range(len(samples)), key=lambda k: (self.depth(samples[k]), -k))
        s = samples[best]
        return Gate(peer=peer, u=s.u, v=s.v, peer_u=s.peer_u, peer_v=s.peer_v, zone=max(s.zone, 0),
                    peer_zone=max(s.peer_zone, 0), samples=min(self._count[peer], 2**31))

    def report(self, t: float) -> GateReport:
        """Every gate I know (the 64 best backed ones if there are more), sorted by peer id."""
        gates = [g for g in (self.gate_to(p) for p in self.peers()) if g is not None]
        if len(gates) > MAX_GATES:
            gates = sorted(gates, key=lambda g: (-g.samples, g.peer))[:MAX_GATES]
        return GateReport(agent=self.me, t=float(t), gates=tuple(sorted(gates, key=lambda g: g.peer)))


class OverlapGraph:
    """Every agent's ``GateReport`` merged: an undirected edge a-b exists when a reported a gate to
    b, or b to a, backed by at least ``min_samples`` sightings, and neither has been forgotten."""

    def __init__(self, min_samples: int = 3):
        if not (isinstance(min_samples, int) and min_samples >= 1):
            raise ValueError(f"handover.min_samples: must be an integer >= 1, got {min_samples!r}")
        self.min_samples = min_samples
        self._reports: dict[str, dict[str, Gate]] = {}
        self._gone: set[str] = set()

    def update(self, report: GateReport) -> None:
        """The sender's gates replace everything it reported before (it is alive again if forgotten)."""
        self._gone.discard(report.agent)
        self._reports[report.agent] = {g.peer: g for g in report.gates if g.peer != report.agent}

    def forget(self, agent: str) -> None:
        """An agent left: drop its report and every edge to it (until it reports again)."""
        self._reports.pop(agent, None)
        self._gone.add(agent)

    def copy(self) -> "OverlapGraph":
        """An independent copy (gates are immutable): what a reader without the lock may hold."""
        g = OverlapGraph(self.min_samples)
        g._reports = {a: dict(gates) for a, gates in self._reports.items()}
        g._gone = set(self._gone)
        return g

    def agents(self) -> list[str]:
        return sorted(self._reports)

    def _own_gate(self, a: str, b: str) -> Gate | None:
        g = self._reports.get(a, {}).get(b)
        if g is None or g.samples < self.min_samples or a in self._gone or b in self._gone:
            return None
        return g

    def own_gate(self, a: str, b: str) -> Gate | None:
        """The gate towards b that a itself learned (a's own report, backed by ``min_samples``), or
        None. Unlike ``gate_record`` never b's report turned round: what b says is not a's evidence."""
        return self._own_gate(a, b)

    def gate_record(self, a: str, b: str) -> Gate | None:
        """The gate between a and b seen from a: (u, v, zone) in a's image, peer_* in b's. From a's
        own report, else b's report turned round. None without an edge."""
        g = self._own_gate(a, b)
        if g is not None:
            return g
        g = self._own_gate(b, a)
        if g is None:
            return None
        return Gate(peer=b, u=g.peer_u, v=g.peer_v, peer_u=g.u, peer_v=g.v, zone=g.peer_zone,
                    peer_zone=g.zone, samples=g.samples)

    def gate(self, a: str, b: str) -> tuple[float, float] | None:
        """Where, in a's image, a should drive the robot to hand it to b."""
        g = self.gate_record(a, b)
        return None if g is None else (g.u, g.v)

    def _adjacency(self) -> dict[str, set[str]]:
        adj: dict[str, set[str]] = {}
        for a, gates in self._reports.items():
            for b in gates:
                if self._own_gate(a, b) is not None:
                    adj.setdefault(a, set()).add(b)
                    adj.setdefault(b, set()).add(a)
        return adj

    def edges(self) -> list[tuple[str, str]]:
        """Sorted (a, b) pairs with a < b."""
        adj = self._adjacency()
        return sorted((a, b) for a in adj for b in adj[a] if a < b)

    def neighbours(self, a: str) -> list[str]:
        return sorted(self._adjacency().get(a, ()))

    def route(self, src: str, dst: str) -> list[str] | None:
        """A shortest path src -> dst by hop count; among equally short ones the lexicographically
        smallest sequence of agent ids. [src] when src == dst; None when dst cannot be reached."""
        if src == dst:
            return [src]
        adj = self._adjacency()
        if src not in adj or dst not in adj:
            return None
        dist = {dst: 0}  # breadth-first from the goal end
        frontier = [dst]
        while frontier and src not in dist:
            nxt = []
            for a in frontier:
                for b in sorted(adj[a]):
                    if b not in dist:
                        dist[b] = dist[a] + 1
                        nxt.append(b)
            frontier = nxt
        if src not in dist:
            return None
        path = [src]
        while path[-1] != dst:  # each step: the smallest id one hop closer to the goal
            here = path[-1]
            path.append(min(b for b in adj[here] if dist.get(b, -1) == dist[here] - 1))
        return path


# --- who drives ------------------------------------------------------------------------------------------
_NO_ZONE = 1 << 30


def route_ranks(route: list[str] | None) -> dict[str, int]:
    """Rank of each agent on a route: hops to the goal end (the goal's owner has rank 0)."""
    if not route:
        return {}
    n = len(route)
    return {a: n - 1 - i for i, a in enumerate(route)}  # a repeated agent keeps its lower rank


def preference_key(agent: str, zone: int | None, on_route_rank: int | None = None) -> tuple:
    """Sort key among agents that see the robot; the smallest key is preferred:
    1. agents on the current route before the others, the one closest to the goal end first
       (``on_route_rank``: hops to the goal end, see ``route_ranks``; None: not on the route);
    2. then the more inner zone (smaller zone index; an unknown zone, None or < 0, last);
    3. then the agent id. Distinct agents never get equal keys: the order is total."""
    on_route = on_route_rank is not None
    zone_key = zone if zone is not None and zone >= 0 else _NO_ZONE
    return (0 if on_route else 1, on_route_rank if on_route else 0, zone_key, agent)


def preferred(candidates: Iterable[tuple[str, int | None, int | None]]) -> str | None:
    """The preferred agent among (agent, zone, on_route_rank) candidates (None if none). The result
    does not depend on the order of the candidates."""
    best = None
    for agent, zone, rank in candidates:
        key = preference_key(agent, zone, rank)
        if best is None or key < best:
            best = key
    return None if best is None else best[3]


def should_hand_off(own_zone: int, other_zone: int, margin: int = 1) -> bool:
    """Practice, between episodes: hand off only to an agent that sees the robot at least
    ``margin`` zones more inner than the holder does."""
    if margin < 0:
        raise ValueError(f"handover.margin: must be >= 0, got {margin!r}")
    return other_zone >= 0 and other_zone <= own_zone - margin


def route_hand_off_due(d_to_gate_px: float, success_px: float, next_zone: int | None,
                       gate_peer_zone: int) -> bool:
    """On a route: hand off to the next agent when the robot has reached the gate (its image
    distance to the gate is within the success distance) or when the next agent already sees it
    (``next_zone`` not None) at a zone no more outer than the gate's ``peer_zone``."""
    if d_to_gate_px <= success_px:
        return True
    return next_zone is not None and 0 <= next_zone <= gate_peer_zone
