"""The Vision Agent's policy: which table it starts from, which records it adopts, and how its own
table is saved and shared (the paper's knowledge distribution, SPEC section 5).

``PolicyKeeper``: at the start, the agent's own stored table, else a policy file (``--policy``),
else (joining) the best record its peers serve, else zero knowledge; while running, a record pushed
by an operator (``odvs-agent policy push``), or (a zero-knowledge agent early in its life) a peer's
record that came later. Every table in use is the agent's own record, versioned, with its lineage;
``current`` is what the controller drives and learns with (``agent.controller.PolicyRef``). A new
version is made every ``control.publish_every_episodes`` episodes and at the end; the saver thread
encodes it, writes it atomically to ``<state_dir>/<id>/policy.npz`` and publishes it on
``odvs/policy/<id>``, so the frame loop never waits for the disk.

Threads: the frame loop (``start``, ``apply_pending``, ``note``, ``offer_deferred``), Zenoh callbacks
(``on_policy``, ``on_query``) and the saver thread (``saver_loop``) share ``store``, ``origin``,
``episodes`` and ``pending`` under ``lock``, which is never held while anything else is locked.
``record`` and ``current`` are replaced by the frame loop only (under the lock), which also reads
them without it. ``query_budget`` (the serving budget of ``on_query``) has a lock of its own.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from protocol import keys
from protocol.policy_record import DEFAULT_MAX_BYTES, PolicyRecord, encode_record, make_record
from runtime.ratelimit import TokenBucket

from .situation import EpisodeNote, PolicyRef
from .image_state import ABANDONED
from .learner import OnlineLearner
from .policy_file import PolicyFileError, load_policy
from .prober import Prober
from .policy_store import Held, PolicyStore, candidate_order, load_own, origin_mismatch, rank_key, save_own
from .settings import AgentConfig

log = logging.getLogger("odvs.agent")


class PolicyKeeper:
    """``warn(kind, line)``: a refusal (rate-limited by the caller); ``event(line)``: a line worth
    the log and the recording (adoptions)."""

    def __init__(self, cfg: AgentConfig, warn: Callable[[str, str], None], event: Callable[[str], None]) -> None:
        self.cfg = cfg
        self.me = cfg.id
        self.lcfg = cfg.learning
        self.warn, self.event = warn, event
        self.lock = threading.Lock()
        self.store = PolicyStore(self.lcfg.layout_id, verifier=cfg.push_verifier(),
                                 origin_verifier=cfg.origin_verifier())
        self.signer = cfg.origin_signer()  # signs this agent's own records (a secured site)
        self.record: PolicyRecord | None = None
        self.origin: str | None = None  # where the table in use came from: restored, file:..., zero, an origin
        self.current: PolicyRef | None = None
        self.pending: str | None = None  # an origin whose stored record is to be adopted
        self.deferred: list[tuple[str, bytes]] = []  # replicas collected at the join, stored one per frame
        self.episodes_since_save = 0
        self.episodes = 0  # episodes of the table in use (for the adoption window)
        self.adopted_after_s: float | None = None  # session open -> the join's adoption; None: none yet
        self.session_open_wall = time.time()
        self._saves: queue.Queue = queue.Queue(maxsize=1)
        self.query_budget = TokenBucket(cfg.policy_queries_per_s, cfg.policy_query_burst)  # on_query's
        self.probes: dict[str, float] = {}  # the last adoption's probe successes, by origin (and "zero")
        self.prober: Prober | None = None  # the probe child (``prepare``), while a join may need it

    def prepare(self) -> None:
        """Before the session opens: start the probe child when a join may need it, so that it has
        loaded the kernel by the time the candidates are in (``_choose`` starts one otherwise)."""
        if self.will_probe():
            self._start_prober()

    def _start_prober(self) -> None:
        if self.prober is None and self.cfg.adopt_probe_tests > 0:
            self.prober = Prober(self.lcfg.name, self.lcfg.lem.max_start_tries, self.cfg.adopt_probe_tests,
                                 self.cfg.adopt_probe_timeout_wall_s)
            self.prober.start()

    def will_probe(self) -> bool:
        """Whether this agent may join by probing: nothing of its own, no policy file, probes on."""
        cfg = self.cfg
        return (cfg.adopt in ("best", "rank") and cfg.adopt_probe_tests > 0 and not cfg.policy
                and not cfg.own_policy_path.exists())

    # --- records ---------------------------------------------------------------------------------------
    def _record(self, q: np.ndarray, parent_id: str | None, lineage: tuple[str, ...], prior: int, *, version: int,
                episodes: int, success: float | None, tests: int | None, notes: dict | None = None) -> PolicyRecord:
        return make_record(q, self.lcfg.layout_id, parent=parent_id, lineage=lineage, episodes=episodes,
                           episodes_total=prior + episodes, success=success, success_tests=tests,
                           preset=self.lcfg.name, agent=self.me, version=version, notes=notes or {})

    def _child(self, q: np.ndarray, parent: PolicyRecord | None, version: int, success: float | None = None,
               tests: int | None = None, notes: dict | None = None) -> PolicyRecord:
        """A first version of this agent's own record for table ``q``, descending from ``parent``."""
        lineage = () if parent is None else parent.lineage + (parent.policy_id,)
        prior = 0 if parent is None else parent.episodes_total
        return self._record(q, None if parent is None else parent.policy_id, lineage, prior, version=version,
                            episodes=0, success=success, tests=tests, notes=notes)

    def _use(self, rec: PolicyRecord, origin: str) -> None:
        """Drive and learn with ``rec``'s table from now on; its later versions keep its parent and
        lineage, and count episodes on top of what the ancestors had."""
        q = np.array(rec.q, dtype=np.float64, copy=True)
        generation = 0 if self.current is None else self.current.generation + 1
        with self.lock:
            self.record = rec
            self.origin = origin
            self.episodes = 0
        self.current = PolicyRef(generation, q)
        self.episodes_since_save = 0
        self.queue_save(rec)  # encoding (zlib), writing and publishing take tens of ms: the saver does them

    def snapshot(self, learner: OnlineLearner) -> PolicyRecord:
        """A new version of the agent's own record from the live table."""
        rec = self.record
        assert rec is not None
        window = learner.stats()["window"]
        notes = dict(rec.notes)
        if window:
            notes["success_source"] = "online moving window"
        return self._record(learner.q.copy(), rec.parent, rec.lineage, rec.episodes_total - rec.episodes,
                            version=rec.version + 1, episodes=rec.episodes + self.episodes_since_save,
                            success=learner.success_rate if window else rec.success,
                            tests=window if window else rec.success_tests, notes=notes)

    # --- the start ----------------------------------------------------------------------------------------
    def start(self, session) -> None:
        """Choose the table to start from (see the module docstring). A corrupt own file raises: it is
        never overwritten."""
        cfg = self.cfg
        own = load_own(cfg.own_policy_path, self.lcfg.layout_id)
        if own is not None:
            self._use(own, "restored")
            log.info("%s: restored its table from %s (v%d, %s)", self.me, cfg.own_policy_path, own.version,
                     own.policy_id[:19])
            if cfg.policy:  # say so: a flag that does nothing must not look as if it did
                log.warning("%s: agent.policy %s is not used: the state directory holds this agent's own table "
                            "(%s); move that file away to start from the policy file", self.me, cfg.policy,
                            cfg.own_policy_path)
            return
        if cfg.policy:
            src = load_policy(cfg.policy, expected_layout=self.lcfg.layout_id)
            rec = self._child(src.q, src, 1, src.success, src.success_tests, {"success_source": "parent evaluation"})
            self._use(rec, f"file:{Path(cfg.policy).name}"[:80])
            log.info("%s: starts from policy file %s (%s), as its own record %s (version 1, parent %s)", self.me,
                     cfg.policy, src.policy_id[:19], rec.policy_id[:19], src.policy_id[:19])
            return
        if cfg.adopt != "none" and self._join(session):
            return
        self._use(self._child(np.zeros((self.lcfg.state.n_states, self.lcfg.actions.n)), None, 1), "zero")
        log.info("%s: no policy available: starts from zero knowledge", self.me)

    def _join(self, session) -> bool:
        """Verify the best-looking record the peers serve first and adopt it; the other replicas are
        verified and stored afterwards, one per frame, so adoption does not wait for all of them."""
        cfg = self.cfg
        found = collect_records(session, self.me, cfg.adopt_wait_wall_s, cfg.adopt_query_timeout_wall_s,
                                cfg.max_record_bytes, lambda why: self.warn("policy", f"{self.me}: {why}"))
        ordered = candidate_order(found, cfg.adopt)
        stored = 0
        while ordered and stored < (1 if cfg.adopt_probe_tests == 0 else cfg.adopt_probe_max):
            origin, data = ordered.pop(0)
            ok, why = self._offer(origin, data)
            if not ok:
                if why != "duplicate" and not why.startswith("stale"):
                    self.warn("policy", f"{self.me}: {why}")
                continue
            stored += 1
            if cfg.adopt == "best" and origin.startswith("pushed-"):
                break  # the newest signed push comes first: the operator's choice, not probed
        self.deferred = ordered
        held = self._choose()
        if held is None:
            return False
        self.adopt(held.origin, held.record, join=True)
        return True

    def _choose(self) -> Held | None:
        """The record to adopt among those held: a push under ``best`` (the newest), a named origin,
        else (probes on) the best of up to ``adopt_probe_max`` candidates by probe success on this
        agent's own camera model, if it beats zero knowledge there; the claims only order the
        candidates and break ties. The probes run in a child process (``agent.prober``), started with the
        agent: about 2 ms a candidate once it is ready."""
        cfg = self.cfg
        with self.lock:
            held = self.store.choose(cfg.adopt, exclude=self.me)
            pool = [h for o, h in self.store.held().items() if o != self.me]
        if held is None or cfg.adopt_probe_tests == 0 or cfg.adopt.startswith("origin:") \
                or (cfg.adopt == "best" and held.origin.startswith("pushed-")):
            return held
        pool.sort(key=lambda h: rank_key(h.record), reverse=True)
        pool = pool[:cfg.adopt_probe_max]
        self._start_prober()  # (already running when ``prepare`` started it)
        got = self.prober.probe([h.record.q for h in pool]) if self.prober is not None else None
        if got is None:
            why = self.prober.why if self.prober is not None else "no probe process"
            self.warn("policy", f"{self.me}: could not probe the candidates ({why}): adopts none, learns from zero")
            return None
        probes = {h.origin: v for h, v in zip(pool, got[0])}
        probes["zero"] = got[1]
        self.probes = probes
        best = max(pool, key=lambda h: (probes[h.origin], rank_key(h.record)))
        if probes[best.origin] <= probes["zero"]:
            self.warn("policy", f"{self.me}: no record beats zero knowledge on this camera ({self.probes_text()}): "
                                f"adopts none")
            return None
        return best

    def close(self) -> None:
        """End the probe child (the join and the late-adoption window are over, or the agent stops)."""
        if self.prober is not None:
            self.prober.close()
            self.prober = None

    def probes_text(self) -> str:
        return "probes here: " + ", ".join(f"{o} {v:.0%}" for o, v in self.probes.items()) + \
            f", {self.cfg.adopt_probe_tests} episodes each"

    # --- while running -------------------------------------------------------------------------------------
    def adopt(self, origin: str, src: PolicyRecord, join: bool) -> None:
        """Adopt ``src``. ``join``: as part of joining (at the start, or a zero-knowledge agent taking
        a record that came later), which is what ``adopted_after_s`` measures; else a push."""
        version = 1 if self.record is None else self.record.version + 1
        self._use(self._child(src.q, src, version, notes={"adopted_from": origin}), origin)
        # its own record wraps the adopted table: a new id, whose parent is the adopted one (both named)
        own = f"as its own record {self.record.policy_id[:19]} v{self.record.version}"
        if not join:
            self.event(f"{self.me}: adopted the pushed policy {origin} ({src.policy_id[:19]}, success {src.success}) "
                       f"{own}")
            return
        if self.adopted_after_s is None:
            self.adopted_after_s = time.time() - self.session_open_wall
        self.close()  # joined: no more probes
        probed = f"; {self.probes_text()}" if origin in self.probes else ""
        self.event(f"{self.me}: adopted {origin}'s policy {src.policy_id[:19]} (success {src.success}{probed}) "
                   f"{own}, {1000 * self.adopted_after_s:.0f} ms after its session opened")

    def apply_pending(self, between_episodes: bool) -> None:
        """Adopt the record a callback marked: a push at once, a peer's record between episodes."""
        with self.lock:
            origin = self.pending
            if origin is None or not (between_episodes or origin.startswith("pushed-")):
                return
            self.pending = None
            held = self.store.get(origin)
        if held is None:
            return
        join = self.adopted_after_s is None and self.origin == "zero"
        if join and not origin.startswith("pushed-"):
            held = self._choose()  # a peer's record that came later: probed against the others held
            if held is None:
                return
            origin = held.origin
        self.adopt(origin, held.record, join=join)

    def note(self, notes: list[EpisodeNote], learner: OnlineLearner) -> None:
        """Episodes that ended in one frame: once enough of them changed the table, a new version,
        made when an episode ends (not when one is abandoned)."""
        for n in notes:
            if n.changed_table:
                self.episodes_since_save += 1
        with self.lock:
            self.episodes = learner.episodes
        if self.prober is not None and self.episodes >= self.cfg.adopt_until_episodes:
            self.close()  # past the window in which a later record would be adopted
        ended = any(n.outcome != ABANDONED for n in notes)
        if ended and self.episodes_since_save >= self.cfg.control.publish_every_episodes:
            self.save_now(learner)

    def save_now(self, learner: OnlineLearner) -> None:
        rec = self.snapshot(learner)
        with self.lock:
            self.record = rec
        self.episodes_since_save = 0
        self.queue_save(rec)

    def offer_deferred(self) -> None:
        """Verify and store one of the replicas collected at the join (they are re-served later)."""
        if not self.deferred:
            return
        origin, data = self.deferred.pop(0)
        ok, why = self._offer(origin, data)
        if not ok and why != "duplicate" and not why.startswith("stale"):
            self.warn("policy", f"{self.me}: {why}")

    def _offer(self, origin: str, data: bytes, authoritative: bool = False) -> tuple[bool, str]:
        """``store.offer`` after the origin check (a valid record replayed under another origin's key
        is refused and counted like any bad record). ``authoritative``: a put on the origin's own key
        (``on_policy``), not a reply relayed by another agent."""
        why = origin_mismatch(origin, data)
        if why is not None:
            return False, why
        with self.lock:
            return self.store.offer(origin, data, authoritative=authoritative)

    # --- Zenoh callbacks ------------------------------------------------------------------------------------
    def on_policy(self, key: str, payload: bytes) -> None:
        origin = keys.origin_of_policy_key(key)
        if origin is None:
            self.warn("policy", f"{self.me}: refused a record on {key[:100]}: not a policy key")
            return
        if origin == self.me:
            return  # its own record (held locally), or a forgery of it: ignored
        ok, why = self._offer(origin, payload, authoritative=True)
        if not ok:
            if why != "duplicate":
                self.warn("policy", f"{self.me}: {why}")
            return
        log.info("%s: %s", self.me, why)
        cfg = self.cfg
        with self.lock:
            if origin.startswith("pushed-") and cfg.accept_pushed:
                self.pending = origin
            elif self.origin == "zero" and self.episodes < cfg.adopt_until_episodes and cfg.adopt != "none":
                self.pending = origin

    def on_query(self, query) -> None:
        """Serve the records a query asks for, within the serving budget: a query over
        ``policy_queries_per_s`` (burst ``policy_query_burst``) gets no reply, and the replies to one
        query stop at ``policy_reply_max_bytes`` (own record first, then pushed ones, then the rest;
        the first is always sent). Both are refusals, counted like any other."""
        import zenoh
        with query:
            asked = str(query.key_expr)[:100]
            if not self.query_budget.take():
                self.warn("policy_query", f"{self.me}: refused a record query on {asked}: over "
                                          f"{self.cfg.policy_queries_per_s:g} a second (burst "
                                          f"{self.cfg.policy_query_burst})")
                return
            with self.lock:
                held = list(self.store.held().values())
            wanted = [h for h in held if zenoh.KeyExpr(keys.policy(h.origin)).intersects(query.key_expr)]
            wanted.sort(key=lambda h: (h.origin != self.me, not h.origin.startswith("pushed-")))
            cap, sent, left_out = self.cfg.policy_reply_max_bytes, 0, 0
            for h in wanted:
                if sent and sent + len(h.wire) > cap:
                    left_out += 1
                    continue
                query.reply(keys.policy(h.origin), h.wire)
                sent += len(h.wire)
            if left_out:
                self.warn("policy_reply_cap", f"{self.me}: answered a record query on {asked} with "
                                              f"{len(wanted) - left_out} of {len(wanted)} records ({sent} bytes; "
                                              f"agent.policy_reply_max_bytes is {cap})")

    # --- the saver thread -------------------------------------------------------------------------------------
    def queue_save(self, rec: PolicyRecord) -> None:
        try:
            self._saves.put_nowait(rec)
        except queue.Full:  # a save is running: replace the waiting one by this newer version
            try:
                self._saves.get_nowait()
            except queue.Empty:
                pass
            self._saves.put_nowait(rec)

    def saver_loop(self, publisher, stop: threading.Event) -> None:
        """Until ``stop`` is set and nothing waits: store each queued version, then publish it."""
        while not (stop.is_set() and self._saves.empty()):
            try:
                rec = self._saves.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                save_own(self.cfg.own_policy_path, rec)
            except (OSError, PolicyFileError) as exc:
                log.error("%s: could not store its table at %s: %s", self.me, self.cfg.own_policy_path, exc)
            wire = encode_record(rec, origin_signature=self.signer.sign(rec) if self.signer is not None else None)
            with self.lock:
                self.store.offer_record(self.me, rec, wire)
                held = self.store.get(self.me)
            if held is not None:
                publisher.put(held.wire)


def collect_records(session, me: str, wait_s: float, query_timeout_s: float, max_bytes: int = DEFAULT_MAX_BYTES,
                    refuse: Callable[[str], None] = lambda why: None) -> list[tuple[str, bytes]]:
    """Every peer's records: (origin, wire bytes) of every reply, unverified. Gossip links this
    session to the peers a few ms after the first link, so a query that finds nobody is repeated
    until one answers or ``wait_s`` has passed; then one more round collects the stragglers. A
    query ends when every peer it reached has answered, or after ``query_timeout_s``. Identical
    replicas are kept once. A reply over ``max_bytes`` is refused (``refuse(why)``) before it is
    copied."""
    import zenoh

    from runtime.session import sized_payload

    def query(into: dict) -> int:
        replies = session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=query_timeout_s)
        n = 0
        for reply in replies:
            if reply.ok is None:
                continue
            origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
            if origin is None or origin == me:
                continue
            n += 1
            data, why = sized_payload(reply.ok.payload, max_bytes, f"refused a policy record from {origin}")
            if data is None:
                refuse(why)
                continue
            into.setdefault((origin, data), None)
        return n

    deadline = time.monotonic() + wait_s
    seen: dict[tuple[str, bytes], None] = {}
    while True:
        got = query(seen)
        if time.monotonic() >= deadline:
            break
        if got:
            query(seen)
            break
        time.sleep(0.005)
    return list(seen)

