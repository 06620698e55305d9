"""A hostile Zenoh peer for process-level tests: it joins a running odvs system through the
system's seed and sends malformed, oversized, replayed, out-of-order and forged messages on every
key of ``protocol/keys.py``.

It holds its own peer session (loopback only, multicast off), reads the public traffic it needs to
forge convincingly (the bridge's lease state and forwarded commands), and offers one method per
attack family. Every method is bounded (``HostileConfig``), sends with congestion BLOCK so that
every message it counts reaches the subscribers (a DROP put could vanish on the way and make the
receivers' counters look short), and returns how many messages it sent. The breakdown by the
verdict each message should get is kept in ``self.expected[family][label]``, where the label is
the receiver's counter: a bridge verdict (``fenced``, ``bad_request``, ``refused_claim`` ...), a
world refusal kind (``cmd_vel_stale`` ...), or for the agents a pair ``(kind, exempt)``: every
agent counts the message under its rate-limited log kind ``kind`` (``detection``, ``lease`` ...)
except agent ``exempt`` (the one whose own key it was sent on, which ignores its own keys;
None: no exception). ``agent_expected(agent)`` sums them for one agent.

Two kinds of methods:

- ``attack_*``: what content checks must stop (a malformed message, a wrong id, a stale or future
  epoch, a replay, a key that does not match its payload). A receiver that accepts one of these
  has a bug.
- ``forge_*``: well-formed forgeries with ids and epochs read from the public traffic. Content
  checks cannot tell them from the real thing; only transport authentication and a per-role ACL
  can. Tests use them to document that gap, not to hide it.

Use as a context manager (``with HostilePeer(endpoint) as peer:``); ``close`` undeclares every
token and subscriber and closes the session.
"""
from __future__ import annotations

import math
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass

import msgpack
import numpy as np
import zenoh

from protocol import keys
from protocol import messages as m
from protocol.policy_record import DEFAULT_MAX_BYTES, SCHEMA, encode_record, make_record
from runtime.wait import wait_until
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

# A velocity no reference agent ever commands (its actions are round numbers): a Forwarded or a
# wheel command carrying it can only come from the hostile peer.
MARK_V = 0.4321
MARK_W = -0.8765
# A "future" epoch is this far ahead of the current one: no legitimate grant reaches it during a
# test (epochs grow by one per grant), so a forgery meant to be fenced never becomes current.
FUTURE = 1000


@dataclass(frozen=True)
class HostileConfig:
    """Bounds of the hostile peer."""

    repeat: int = 20  # each distinct bad message of a family is sent this many times
    request_repeat: int = 4  # each bad lease request is sent this many times (one get each)
    batch: int = 500  # puts between two short pauses (lets the receivers drain their queues)
    pause_s: float = 0.01  # the pause after each batch
    query_timeout_s: float = 1.0  # wall timeout of each lease request (get)
    peer_wait_s: float = 30.0  # bound for the links to the site's processes before the first put
    state_wait_s: float = 30.0  # bound for a lease state from the bridge before forging


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def mutants(msg, big_field: str | None = None) -> dict[str, bytes]:
    """Malformed variants of the valid message ``msg`` (a protocol.messages message), each refused
    by the strict decoder for its own reason: not msgpack, the wrong msgpack type, a missing or
    extra key, an unknown version, the wrong envelope type, NaN / inf / out-of-range numbers, wrong
    field types, bad ids, and (``big_field``: a str field) more bytes than the type's limit."""
    wire = msgpack.unpackb(m.encode(msg), raw=False)
    rng = np.random.default_rng(len(wire))
    out: dict[str, bytes] = {
        "empty": b"",
        "random bytes": rng.bytes(64),
        "random kilobytes": rng.bytes(4096),
        "msgpack int": _pack(7),
        "msgpack list": _pack([1, 2, 3]),
        "msgpack str": _pack("odvs"),
        "msgpack nil": _pack(None),
        "truncated": m.encode(msg)[: len(m.encode(msg)) // 2],
        "unknown version": _pack({**wire, "ver": 99}),
        "wrong envelope type": _pack({**wire, "type": "no_such_type"}),
        "another message type": _pack({**wire, "type": "estop" if wire["type"] != "estop" else "goal"}),
        "extra key": _pack({**wire, "evil": 1}),
        "int map key": _pack({**wire, 1: 2}),
    }
    first = next(k for k in wire if k not in ("type", "ver"))
    out["missing key"] = _pack({k: v for k, v in wire.items() if k != first})
    for name, value in wire.items():
        if name in ("type", "ver"):
            continue
        if isinstance(value, float):
            out[f"{name} NaN"] = _pack({**wire, name: math.nan})
            out[f"{name} inf"] = _pack({**wire, name: -math.inf})
            out[f"{name} huge"] = _pack({**wire, name: 1e300})
        elif isinstance(value, bool):
            out[f"{name} as str"] = _pack({**wire, name: "yes"})
        elif isinstance(value, int):
            out[f"{name} negative"] = _pack({**wire, name: -5})
            out[f"{name} as float"] = _pack({**wire, name: 1.5})
        elif isinstance(value, str):
            spec = type(msg).FIELDS[name]
            out[f"{name} as int"] = _pack({**wire, name: 42})
            out[f"{name} too long"] = _pack({**wire, name: "x" * (spec.max_len + 1 if spec.kind != "id" else 65)})
            if spec.kind in ("id", "enum"):  # free text may hold any character
                out[f"{name} wildcard"] = _pack({**wire, name: "**"})
                out[f"{name} slash"] = _pack({**wire, name: "a/b"})
    if big_field is not None:
        out["oversized"] = _pack({**wire, big_field: "x" * (type(msg).MAX_BYTES + 1024)})
    return out


def zlib_bomb(wire_record: bytes, inflated_bytes: int = 64 * 2**20) -> bytes:
    """``wire_record`` with its table replaced by a zlib stream of ``inflated_bytes`` zeros."""
    d = msgpack.unpackb(wire_record, raw=False)
    d["body"] = zlib.compress(b"\0" * inflated_bytes, 9)
    return _pack(d)


class HostilePeer:
    """One hostile session against the system of ``robot`` behind ``seed`` (a ``tcp/127.0.0.1:port``)."""

    def __init__(self, seed: str, robot: str, agents: tuple[str, ...], cameras: tuple[str, ...],
                 cfg: HostileConfig = HostileConfig(), peers: int = 1) -> None:
        """Join through ``seed`` and wait until linked to ``peers`` sessions (the seed's and, by
        gossip, every process of the site: peers do not relay, so a put made before the link to a
        receiver exists never reaches it)."""
        if not seed.startswith("tcp/127."):
            raise ValueError(f"the hostile peer only talks to loopback, not {seed!r}")
        self.robot, self.agents, self.cameras, self.cfg = robot, tuple(agents), tuple(cameras), cfg
        self.expected: dict[str, Counter] = {}
        self.sent = Counter()  # family -> messages sent
        self._lock = threading.Lock()
        self._mine: set[bytes] = set()  # lease states this peer put (its own subscriber hears them)
        self.lease: m.LeaseState | None = None  # the last lease state the bridge published
        self.forwarded: list[m.Forwarded] = []
        self.frames: list[bytes] = []  # a few real frames, for replays
        self.tokens: list = []
        self._since_pause = 0
        self.session = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(seed,)))
        try:
            s = self.session
            self._subs = [
                s.declare_subscriber(keys.lease(robot), self._on_lease),
                s.declare_subscriber(keys.forwarded(robot), self._on_forwarded),
                s.declare_subscriber(keys.frame(self.cameras[0]), self._on_frame),
            ]
            if not wait_for_peers(s, peers, cfg.peer_wait_s):
                raise RuntimeError(f"the hostile peer reached fewer than {peers} peers through {seed} "
                                   f"in {cfg.peer_wait_s:g} s")
        except BaseException:
            self.session.close()
            raise

    # --- session ------------------------------------------------------------------------------
    def __enter__(self) -> "HostilePeer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.drop_tokens()
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._subs = []
        self.session.close()

    def _on_lease(self, sample) -> None:
        data = sample.payload.to_bytes()
        st, err = m.try_decode(m.LeaseState, data)
        with self._lock:
            if err is None and data not in self._mine:
                self.lease = st

    def _on_forwarded(self, sample) -> None:
        f, err = m.try_decode(m.Forwarded, sample.payload.to_bytes())
        if err is None:
            with self._lock:
                self.forwarded.append(f)

    def _on_frame(self, sample) -> None:
        with self._lock:
            if len(self.frames) < 3:
                self.frames.append(sample.payload.to_bytes())

    def _forwarded_of(self, epoch: int) -> m.Forwarded:
        """The last forwarded command of ``epoch`` (waits a bounded time for one)."""
        def last():
            with self._lock:
                mine = [f for f in self.forwarded if f.epoch == epoch]
            return mine[-1] if mine else None
        return wait_until(last, self.cfg.state_wait_s, f"a forwarded command of epoch {epoch} (heard by the hostile peer)")

    def public_lease(self, held: bool = False) -> m.LeaseState:
        """The bridge's latest lease state, as anyone on the network reads it. ``held``: wait (a
        bounded time) for a held lease whose holder has had a command forwarded under it."""
        def current():
            with self._lock:
                st = self.lease
                fwd = any(f.epoch == st.epoch for f in self.forwarded) if st is not None else False
            return st if st is not None and (not held or (st.holder is not None and fwd)) else None
        return wait_until(current, self.cfg.state_wait_s,
                          "a " + ("held " if held else "") + "lease state from the bridge (heard by the hostile peer)")

    def last_forwarded(self) -> m.Forwarded | None:
        with self._lock:
            return self.forwarded[-1] if self.forwarded else None

    # --- sending ------------------------------------------------------------------------------
    def _put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self._since_pause += 1
        if self._since_pause >= self.cfg.batch:
            self._since_pause = 0
            time.sleep(self.cfg.pause_s)  # pacing: the receivers' 256-slot queues drain meanwhile

    def _send(self, family: str, verdict: str, key, payloads, repeat: int | None = None) -> int:
        """Put each payload ``repeat`` times on ``key`` (a key, or a function of the payload)."""
        payloads = list(payloads)
        n = 0
        for _ in range(self.cfg.repeat if repeat is None else repeat):
            for p in payloads:
                self._put(key(p) if callable(key) else key, p)
                n += 1
        self.expected.setdefault(family, Counter())[verdict] += n
        self.sent[family] += n
        return n

    def _family_total(self, family: str, before: int) -> int:
        return self.sent[family] - before

    def agent_expected(self, agent: str) -> Counter:
        """kind -> how many messages ``agent`` must count as refused under that kind."""
        out = Counter()
        for counts in self.expected.values():
            for label, n in counts.items():
                if isinstance(label, tuple) and label[1] != agent:
                    out[label[0]] += n
        return out

    def expected_total(self, labels: tuple[str, ...]) -> int:
        """Messages sent whose (bridge or world) label is one of ``labels``."""
        return sum(n for counts in self.expected.values() for label, n in counts.items() if label in labels)

    # --- examples of valid messages (the templates that are broken or forged) -----------------
    def _command(self, **kw) -> m.Command:
        now = time.time()
        base = dict(robot=self.robot, agent=self.agents[0], epoch=1, seq=1, v=MARK_V, w=MARK_W, t_wall=now,
                    rx_wall=now)
        return m.Command(**{**base, **kw})

    def _lease_state(self, **kw) -> m.LeaseState:
        base = dict(robot=self.robot, epoch=1, holder=None, cause="heartbeat", estop=False, t_wall=time.time())
        return m.LeaseState(**{**base, **kw})

    def _goal(self, **kw) -> m.Goal:
        base = dict(robot=self.robot, goal_id="hostile-goal", agent=self.agents[0], u=320.0, v=240.0,
                    t_wall=time.time())
        return m.Goal(**{**base, **kw})

    def _goal_status(self, **kw) -> m.GoalStatus:
        base = dict(robot=self.robot, goal_id="hostile-goal", agent=self.agents[0], state="failed",
                    next_agent=None, t_wall=time.time(), detail="hostile")
        return m.GoalStatus(**{**base, **kw})

    def _wheel(self, **kw) -> m.WheelCommand:
        base = dict(robot=self.robot, seq=10**9, v=MARK_V, w=MARK_W, t_wall=time.time())
        return m.WheelCommand(**{**base, **kw})

    # ============================================================ attacks content checks must stop
    def attack_frames(self) -> int:
        """Malformed and oversized frames, a frame naming another camera, bgr8 data of the wrong
        size, on every camera's key."""
        before = self.sent["frames"]
        cam = self.cameras[0]
        good = m.Frame(camera=cam, seq=1, t=1.0, width=4, height=2, encoding="bgr8", data=bytes(24))
        bad = list(mutants(good).values())
        wire = msgpack.unpackb(m.encode(good), raw=False)
        bad.append(_pack({**wire, "data": bytes(23)}))  # 4x2 bgr8 needs 24 bytes
        bad.append(_pack({**wire, "width": 5000}))
        oversized = _pack({**wire, "data": bytes(m.Frame.MAX_BYTES + 1)})
        for c in self.cameras:
            self._send("frames", "frame", keys.frame(c), bad)
            self._send("frames", "frame", keys.frame(c), [oversized], repeat=2)
            other = m.encode(m.Frame(camera="ghost-cam", seq=1, t=1.0, width=4, height=2, encoding="bgr8",
                                     data=bytes(24)))
            self._send("frames", "frame", keys.frame(c), [other])
        return self._family_total("frames", before)

    def attack_detections(self) -> int:
        """Malformed detections on every agent's key; well-formed ones whose key does not match
        the payload's agent, or naming another robot."""
        before = self.sent["detections"]
        a0, a1 = self.agents[0], self.agents[1]
        good = m.Detection(agent=a0, robot=self.robot, seq=1, frame_seq=1, t=1.0, seen=True, u=300.0, v=200.0,
                           heading=0.0, confidence=0.9, radius_px=50.0, zone=1)
        for a in self.agents:  # malformed: refused by every agent (decoding comes first)
            self._send("detections", ("detection", None), keys.detection(a),
                       mutants(replace_msg(good, agent=a)).values())
        # a peer's detection on a third key (every agent refuses it), and one for another robot on
        # a1's key: normal traffic on a site with two robots (not counted; the others take a1 for
        # another robot's agent until a1's next own detection, which names theirs)
        self._send("detections", ("detection", None), keys.detection("ghost1"), [m.encode(replace_msg(good, agent=a1))])
        self._send("detections", "other_robot", keys.detection(a1),
                   [m.encode(replace_msg(good, agent=a1, robot="r9"))])
        return self._family_total("detections", before)

    def attack_gates(self) -> int:
        """Malformed gate reports, more than 64 gates, a key that does not match the reporter."""
        before = self.sent["gates"]
        gate = m.Gate(peer=self.agents[1], u=300.0, v=200.0, peer_u=310.0, peer_v=210.0, zone=1, peer_zone=1,
                      samples=5)
        good = m.GateReport(agent=self.agents[0], t=1.0, gates=(gate,))
        wire = msgpack.unpackb(m.encode(good), raw=False)
        too_many = _pack({**wire, "gates": [msgpack.unpackb(_pack(wire["gates"][0]))] * 65})
        for a in self.agents:
            self._send("gates", ("gates", None), keys.gates(a), [*mutants(replace_msg(good, agent=a)).values(), too_many])
        self._send("gates", ("gates", None), keys.gates("ghost1"), [m.encode(good)])
        return self._family_total("gates", before)

    def attack_status(self) -> int:
        """Malformed agent statuses on every agent's key (only tools read statuses). Well-formed
        ones only under ghost ids, so an observer's view of the real agents stays true."""
        before = self.sent["status"]
        good = m.AgentStatus(agent="ghost1", robot=self.robot, t_wall=time.time(), mode="idle", sees_robot=False,
                             holder=True, epoch=10**6, policy_id=None, policy_version=0, policy_origin=None,
                             episodes=0, success_window=0.0, mission=-1, frames=0, frames_dropped=0, detect_ms=0.0,
                             peers=0, gates=0, rejected=0, adopted_after_s=None, goal_id=None)
        for a in self.agents:
            self._send("status", "refused", keys.status(a), mutants(good).values())
        self._send("status", "ignored", keys.status("ghost2"), [m.encode(good)])
        return self._family_total("status", before)

    def attack_liveliness(self) -> int:
        """Tokens with keys that are not an agent id (bad characters, too long, extra chunks), and
        borrowed tokens of the running agents (tokens are not exclusive: another holder of the same
        key changes nothing, and its leaving must not look like the agent leaving). Held until
        ``drop_tokens``."""
        bad_keys = [f"{keys.ROOT}/alive/va/{'x' * 100}", f"{keys.ROOT}/alive/va/a b", f"{keys.ROOT}/alive/va/x/y",
                    f"{keys.ROOT}/alive/va/x.y", f"{keys.ROOT}/alive/bridge/{self.robot}/extra"]
        borrowed = [keys.alive_agent(a) for a in self.agents] + [keys.alive_bridge(self.robot), keys.ALIVE_SIM]
        for k in bad_keys + borrowed:
            self.tokens.append(self.session.liveliness().declare_token(k))
        n = len(bad_keys) + len(borrowed)
        self.expected.setdefault("liveliness", Counter())["ignored"] += n  # no counter: nothing to refuse
        self.sent["liveliness"] += n
        return n

    def drop_tokens(self) -> None:
        for t in self.tokens:
            try:
                t.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.tokens = []

    def _as_agent(self, payload: bytes | None, cls) -> str:
        """The agent whose key a payload goes on: the one it names (the bridge checks that key and
        payload agree), or a made-up id for what does not decode."""
        msg, _ = (None, None) if payload is None else m.try_decode(cls, payload)
        return msg.agent if msg is not None else "hostile1"

    def command_key(self, payload: bytes) -> str:
        return keys.command(self.robot, self._as_agent(payload, m.Command))

    def lease_request(self, payload: bytes | None, as_agent: str | None = None) -> m.LeaseReply | None:
        """One get on the bridge's queryable, on the key of ``as_agent`` (default: the agent the
        request names); its decoded reply (None: no or bad reply)."""
        kw = {} if payload is None else {"payload": payload}
        key = keys.lease_request(self.robot, as_agent or self._as_agent(payload, m.LeaseRequest))
        replies = self.session.get(key, timeout=self.cfg.query_timeout_s, **kw)
        for r in replies:
            if r.ok is not None:
                rep, err = m.try_decode(m.LeaseReply, r.ok.payload.to_bytes())
                return rep
        return None

    def attack_lease_requests(self) -> tuple[int, int]:
        """Claims, renews, releases and hand-offs the bridge must refuse: another live agent's id
        (not the holder), the holder's id with stale and future epochs, a successor without a
        liveliness token or equal to the holder, another robot id, malformed and empty payloads.
        Returns (requests sent, replies with ok true)."""
        st = self.public_lease(held=True)
        holder, epoch = st.holder, st.epoch
        other = next(a for a in self.agents if a != holder)
        req = lambda **kw: m.LeaseRequest(**{**dict(robot=self.robot, agent=other, op="claim", epoch=0,  # noqa: E731
                                                    successor=None, reason="hostile"), **kw})
        refused = [
            req(),  # held by another
            req(agent="ghost1"),  # no token, and held anyway
            req(op="renew", epoch=epoch), req(op="release", epoch=epoch),
            req(op="handoff", epoch=epoch, successor=other),  # not the holder
            req(agent=holder, op="renew", epoch=epoch - 1), req(agent=holder, op="renew", epoch=epoch + FUTURE),
            req(agent=holder, op="release", epoch=max(epoch - 1, 0)), req(agent=holder, op="release", epoch=2**62),
            req(agent=holder, op="handoff", epoch=epoch + FUTURE, successor=other),
            req(agent=holder, op="handoff", epoch=epoch, successor="ghost1"),  # no token
            req(agent=holder, op="handoff", epoch=epoch, successor=holder),
        ]
        bad = [req(robot="r9", agent=holder, op="release", epoch=epoch)]  # another robot: bad_request
        malformed = list(mutants(req()).values())
        sent = granted = 0
        for _ in range(self.cfg.request_repeat):
            for r in refused:
                rep = self.lease_request(m.encode(r))
                sent += 1
                granted += bool(rep is not None and rep.ok)
                self.expected.setdefault("lease_requests", Counter())[f"refused_{r.op}"] += 1
            for p in [m.encode(x) for x in bad] + malformed:
                rep = self.lease_request(p)
                sent += 1
                granted += bool(rep is not None and rep.ok)
                self.expected["lease_requests"]["bad_request"] += 1
        for _ in range(2):  # a get without a payload
            rep = self.lease_request(None)
            sent += 1
            granted += bool(rep is not None and rep.ok)
            self.expected["lease_requests"]["bad_request"] += 1
        for _ in range(self.cfg.request_repeat):  # the holder's own valid renew, on another agent's key
            rep = self.lease_request(m.encode(req(agent=holder, op="renew", epoch=epoch)), as_agent=other)
            sent += 1
            granted += bool(rep is not None and rep.ok)
            self.expected["lease_requests"]["bad_request"] += 1
        self.sent["lease_requests"] += sent
        return sent, granted

    def attack_lease_states(self) -> int:
        """Lease states the agents must refuse or ignore: malformed, another robot, a holder that
        has no liveliness token (at stale, current and future epochs), and late (lower) epochs."""
        before = self.sent["lease_states"]
        st = self.public_lease()
        good = self._lease_state(epoch=st.epoch, holder=st.holder)
        refused = [*mutants(good).values(), m.encode(replace_msg(good, robot="r9"))]
        refused += [m.encode(replace_msg(good, holder="ghost1", epoch=e))
                    for e in (max(st.epoch - 1, 0), st.epoch, st.epoch + 1, st.epoch + FUTURE, 2**62)]
        late = [m.encode(replace_msg(good, epoch=max(st.epoch - 1, 0), holder=h)) for h in (None, *self.agents)]
        with self._lock:
            self._mine.update(refused + late)
        self._send("lease_states", ("lease", None), keys.lease(self.robot), refused)
        self._send("lease_states", "late", keys.lease(self.robot), late)
        return self._family_total("lease_states", before)

    def attack_commands(self) -> int:
        """Commands the bridge must drop, each for a known verdict: malformed (NaN, huge, wrong
        types: bad_request), another robot (bad_request), another live agent's id, stale and
        future epochs (fenced), replays of the holder's last accepted command (out_of_order), and
        commands with a seq ahead but an old or future send time (stale)."""
        before = self.sent["commands"]
        st = self.public_lease(held=True)
        holder, epoch = st.holder, st.epoch
        other = next(a for a in self.agents if a != holder)
        last = self._forwarded_of(epoch)
        c = self._command(agent=holder, epoch=epoch)
        stale_epochs = [epoch - 1, 1] if epoch >= 2 else []  # epoch 1 has no past
        self._send("commands", "bad_request", self.command_key,
                   [*mutants(c).values(), m.encode(replace_msg(c, robot="r9"))])
        self._send("commands", "fenced", self.command_key, [
            m.encode(replace_msg(c, agent=other, seq=10**9)), m.encode(replace_msg(c, agent="ghost1", seq=10**9)),
            *[m.encode(replace_msg(c, epoch=e, seq=10**9)) for e in stale_epochs],
            m.encode(replace_msg(c, epoch=epoch + FUTURE, seq=10**9)), m.encode(replace_msg(c, epoch=2**62, seq=10**9)),
            m.encode(replace_msg(c, agent=other, v=99.0, w=-99.0, seq=10**9))])
        # replays: the holder's own last accepted seq (and lower) again, with a fresh stamp
        self._send("commands", "out_of_order", self.command_key,
                   [m.encode(replace_msg(c, seq=s, t_wall=time.time())) for s in (last.seq, max(last.seq - 1, 0), 0)])
        now = time.time()
        # the holder's id, epoch and next seq, on another agent's key: the key must name the sender
        self._send("commands", "bad_request", keys.command(self.robot, other),
                   [m.encode(replace_msg(c, seq=last.seq + 1, t_wall=time.time()))])
        self._send("commands", "stale", self.command_key,
                   [m.encode(replace_msg(c, seq=2**62, t_wall=now - 3600.0)),
                    m.encode(replace_msg(c, seq=2**62, t_wall=now + 3600.0))])
        return self._family_total("commands", before)

    def attack_estop(self) -> int:
        """Malformed e-stops and a well-formed engage for another robot (both bad_request)."""
        before = self.sent["estop"]
        good = m.EStop(robot=self.robot, engage=True, by="hostile", reason="hostile")
        self._send("estop", "bad_request", keys.estop(self.robot),
                   [*mutants(good).values(), m.encode(replace_msg(good, robot="r9")),
                    m.encode(replace_msg(good, robot="r9", engage=False))])
        return self._family_total("estop", before)

    def attack_goals(self) -> int:
        """Malformed goals and goal statuses, and well-formed ones for another robot."""
        before = self.sent["goals"]
        g, gs = self._goal(), self._goal_status()
        self._send("goals", ("goal", None), keys.goal(self.robot), [*mutants(g).values(), m.encode(replace_msg(g, robot="r9"))])
        self._send("goals", ("goal_status", None), keys.goal_status(self.robot, gs.agent),
                   [*mutants(gs).values(), m.encode(replace_msg(gs, robot="r9", state="reached"))])
        # a well-formed "reached" in another agent's name, on the hostile sender's own key
        self._send("goals", ("goal_status", None), keys.goal_status(self.robot, "hostile"),
                   [m.encode(replace_msg(gs, state="reached"))])
        return self._family_total("goals", before)

    def attack_policies(self, q: np.ndarray, layout: str, genuine: dict[str, bytes]) -> int:
        """Policy records every agent must refuse: random, truncated, oversized (16 MiB + 1 byte), a zlib
        bomb, a wrong digest, an unknown schema, valid records under an origin they do not belong
        to (another agent's id, a ghost's, a pushed origin that is not derived from their id), and
        genuine records (``genuine``: origin -> wire bytes, as served) replayed under another
        origin. Genuine records replayed under their own origin are duplicates (ignored)."""
        before = self.sent["policies"]
        evil = make_record(q, layout, episodes=1, success=1.0, success_tests=10**6, preset="paper", agent="evil",
                           version=10**6)
        wire = encode_record(evil)
        d = msgpack.unpackb(wire, raw=False)
        tampered = _pack({**d, "success_tests": d["success_tests"] - 1})
        schema2 = _pack({**d, "schema": SCHEMA.rsplit("/", 1)[0] + "/2"})
        bombs = [zlib_bomb(wire)]
        # one byte over the record limit: larger ones (over SessionConfig.max_message_bytes) Zenoh drops
        # before any agent sees them (tests/test_transport_limits.py), this one each agent must refuse
        huge = bytes(DEFAULT_MAX_BYTES + 1)
        rng = np.random.default_rng(9)
        bad = [rng.bytes(3000), wire[: len(wire) // 2], tampered, schema2, *bombs]
        for a in (*self.agents, "ghost1"):  # an agent ignores its own origin's key
            exempt = a if a in self.agents else None
            self._send("policies", ("policy", exempt), keys.policy(a), bad, repeat=2)
            self._send("policies", ("policy", exempt), keys.policy(a), [huge], repeat=1)
        # valid records under an origin that is not theirs
        a0 = self.agents[0]
        self._send("policies", ("policy", a0), keys.policy(a0), [wire], repeat=2)  # made by agent "evil"
        self._send("policies", ("policy", None), keys.policy("ghost1"), [wire], repeat=2)
        self._send("policies", ("policy", None), keys.policy("pushed-000000000000"), [wire], repeat=2)
        for origin, data in genuine.items():
            for a in self.agents:
                if a != origin:
                    self._send("policies", ("policy", a), keys.policy(a), [data], repeat=2)
            self._send("policies", "duplicate", keys.policy(origin), [data], repeat=2)
        return self._family_total("policies", before)

    def attack_sim(self) -> int:
        """The world's keys: malformed wheel commands and control requests, ones for another robot,
        and replays of a wheel command with an old or future send time."""
        before = self.sent["sim"]
        w = self._wheel()
        ctl = m.SimControl(robot=self.robot, op="place", x=1e5, y=1e5, yaw=0.0)
        self._send("sim", "cmd_vel_malformed", keys.sim_cmd_vel(self.robot), mutants(w).values())
        self._send("sim", "cmd_vel_other_robot", keys.sim_cmd_vel(self.robot), [m.encode(replace_msg(w, robot="r9"))])
        now = time.time()
        self._send("sim", "cmd_vel_stale", keys.sim_cmd_vel(self.robot),
                   [m.encode(replace_msg(w, t_wall=now - 3600.0)), m.encode(replace_msg(w, t_wall=now + 3600.0))])
        self._send("sim", "control_malformed", keys.sim_control(self.robot), mutants(ctl).values())
        self._send("sim", "control_other_robot", keys.sim_control(self.robot), [m.encode(replace_msg(ctl, robot="r9"))])
        return self._family_total("sim", before)

    def attack_replayed_frames(self) -> int:
        """Real frames recorded earlier, replayed (an old view of the world)."""
        with self._lock:
            frames = list(self.frames)
        return self._send("frames_replayed", "accepted", keys.frame(self.cameras[0]), frames, repeat=2)

    # ============================================================ forgeries only an ACL can stop
    def forge_holder_command(self, seq_ahead: int = 1) -> m.Command:
        """A command with the holder's id, the current epoch (both in the public lease state) and a
        seq just above the last one the bridge forwarded (public too), marked with MARK_V/MARK_W."""
        st = self.public_lease()
        last = self.last_forwarded()
        seq = (last.seq if last is not None and last.epoch == st.epoch else 0) + seq_ahead
        cmd = self._command(agent=st.holder, epoch=st.epoch, seq=seq)
        self._put(keys.command(self.robot, cmd.agent), m.encode(cmd))
        self.sent["forged"] += 1
        return cmd

    def forge_wheel_command(self) -> m.WheelCommand:
        """A fresh wheel command straight to the simulated platform, with a seq above any driver's."""
        w = self._wheel(seq=2**62, t_wall=time.time())
        self._put(keys.sim_cmd_vel(self.robot), m.encode(w))
        self.sent["forged"] += 1
        return w

    def forge_lease_state(self, holder: str | None = None, epoch_ahead: int = 10**6) -> m.LeaseState:
        """A lease state at a far future epoch naming ``holder`` (None: the robot is free)."""
        st = self.public_lease()
        forged = self._lease_state(epoch=st.epoch + epoch_ahead, holder=holder)
        data = m.encode(forged)
        with self._lock:
            self._mine.add(data)
        self._put(keys.lease(self.robot), data)
        self.sent["forged"] += 1
        return forged

    def forge_release(self) -> m.LeaseReply | None:
        """A release in the holder's name with the current epoch (both public)."""
        st = self.public_lease()
        self.sent["forged"] += 1
        return self.lease_request(m.encode(m.LeaseRequest(robot=self.robot, agent=st.holder, op="release",
                                                          epoch=st.epoch, successor=None, reason="forged")))


def replace_msg(msg, **changes):
    """A copy of a frozen, self-validating protocol message with some fields changed."""
    return m.replace(msg, **changes)
