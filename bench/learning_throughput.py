"""Learning throughput of one Vision Agent: our compiled sparse-trace SARSA(lambda) + LEM against a
textbook dense SARSA(lambda), side by side in one process on one core.

Run:  python -m bench.learning_throughput [--seconds S] [--json] [--quick]

What is compared (environment steps per second of learning, and the wall time of one training):

1. ours              ``agent.train.train(preset("paper"), seed)``: whole first-agent trainings (full
                     LEM curriculum, 1120 missions), compiled kernel, sparse trace list. Several seeds
                     and repeats, median reported. The one-time numba compile is excluded: a warm-up
                     call comes first and is reported on its own, together with a cold start from an
                     empty numba cache in a fresh process.
2. dense, numpy      ``agent.reference.reference_train``: the readable reference learner, unchanged. A
                     Python loop over steps and, on every step, ``Q += alpha*delta*E; E *= gamma*lam``
                     over the whole 7680 x 15 table: the way common RL libraries and textbooks write
                     SARSA(lambda). This is the baseline every ratio is taken against.
3. dense, compiled   ``dense_sarsa_episode``/``dense_lem_chunk`` below: the same dense update (one
                     fused pass over all of Q and E per step), compiled with numba like ours. Ours vs
                     this row is the gain of the sparse traces alone; this row vs row 2 is the gain of
                     compiling alone.
4. env step only     ``agent.kernel.env_step`` in a compiled loop with random actions and no learning
                     (episode restarts included): context, what the world alone costs per step.
                     Not a strict ceiling: a random policy's episodes and starts differ from training's.

Why the comparison is fair: every learner calls the same compiled world functions
(``agent.kernel.sample_start``, ``env_step``, ``eps_greedy``, ``mission_value``), draws from the same
splitmix64 stream seeded the same way (``agent.kernel.new_rng``) in the same order, and follows the same
LEM curriculum (``agent.lem.missions_for``, the same shift test and cap). Given a seed, the learners
therefore run the same episodes: the "agreement" lines check it by running ours over each baseline's
episode prefix and comparing step counts and Q-tables (with ``trace_cutoff = 0`` ours is bit for bit
the dense update). The dense baselines are too slow for a whole training (~10^6 steps), so they run a
prefix of the same curriculum for a wall-time budget (``--seconds``; the reference learner takes an
episode count, chosen from a short probe of its rate so that it runs about that long). Their per-step
cost does not depend on where in the curriculum a step falls (the dense update costs the same on every
step), and the whole-training time shown for them is that rate applied to ours' step count ("est.").

One core: nothing here starts a thread (no ``parallel=True`` kernel, no BLAS call); when run as a script,
numba's and the BLAS/OpenMP thread pools are also capped at 1 before they load. The measured ratio of
process CPU time to wall time is printed as the evidence. Timings on a shared machine are noisy
(frequency scaling, other processes): repeat the run and compare medians.
"""
from __future__ import annotations

import os

if __name__ == "__main__":
    # Must happen before numba / numpy load their thread pools (only effective when run as a script).
    for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = "1"

import argparse
import dataclasses
import json
import math
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
from numba import njit

from agent import kernel as K
from agent.config import LearningConfig, preset
from agent.lem import missions_for
from agent.reference import reference_train
from agent.train import train

REPO = Path(__file__).resolve().parents[1]
NOISE_NOTE = ("Timings are noisy (shared machine, CPU frequency scaling, other processes): "
              "repeat the run and compare medians.")
TARGET_RATIO = 100.0  # the issue's targets, measured and reported, never asserted
TARGET_STEPS_PER_S = 1_000_000.0
TARGET_TRAINING_S = 5.0


# --- the dense compiled baseline ---------------------------------------------------------------------
# Not cached to disk (cache=True): numba's cache does not notice edits to the agent.kernel functions
# these call, and a stale baseline would be worse than the ~1 s compile (reported separately).
@njit(nogil=True)
def dense_sarsa_episode(Q, E, pose, tu, tv, s, P, L, eps, rng):
    """``agent.kernel.sarsa_episode`` with a dense trace matrix E: every step updates every entry of
    Q and E (one fused pass). Same world calls and random draws in the same order. Returns
    (outcome, steps, return)."""
    gl = L.gamma * L.lam
    q = Q.reshape(Q.size)  # flat views: one contiguous loop vectorises better than two nested
    e = E.reshape(E.size)
    E[:, :] = 0.0  # traces reset at every episode start
    ret = 0.0
    a = K.eps_greedy(Q, s, eps, rng)
    for t in range(P.max_steps):
        status, r, s2 = K.env_step(pose, a, tu, tv, P, rng)
        ret += r
        a2 = 0
        if status == K.RUNNING:
            a2 = K.eps_greedy(Q, s2, eps, rng)
            delta = r + L.gamma * Q[s2, a2] - Q[s, a]
        else:
            delta = r - Q[s, a]
        if L.singh_sutton:
            E[s, :] = 0.0
        E[s, a] = 1.0
        ad = L.alpha * delta
        for i in range(q.size):
            q[i] += ad * e[i]
            e[i] *= gl
        if status != K.RUNNING:
            return status, t + 1, ret
        s = s2
        a = a2
    return K.TIMEOUT, P.max_steps, ret


@njit(nogil=True)
def dense_lem_chunk(Q, E, P, L, mission, lo, hi, delta_t, cap, hist, progress, budget,
                    eps_floor, eps_amp, eps_tau, max_tries, rng, stats):
    """``agent.kernel.lem_chunk`` with ``dense_sarsa_episode``: same starts, epsilon schedule, shift
    test (eq. 3) and cap; same arguments and return codes (0 budget used, 1 shift, 2 cap, 3 no start)."""
    start = np.empty(5)
    pose = np.empty(3)
    ratio = L.alpha * (1.0 - L.gamma) / L.gamma
    for _ in range(budget):
        s = K.sample_start(P, rng, mission[0], mission[1], mission[2], mission[3], max_tries, start)
        if s < 0:
            return 3
        pose[0], pose[1], pose[2] = start[0], start[1], start[2]
        eps = eps_floor + eps_amp * math.exp(-progress[1] / eps_tau)
        outcome, steps, ret = dense_sarsa_episode(Q, E, pose, start[3], start[4], s, P, L, eps, rng)
        stats[0] += 1
        stats[1] += steps
        if outcome == K.SUCCESS:
            stats[2] += 1
        stats[3] += ret
        progress[0] += 1
        progress[1] += 1
        t = progress[0]
        v_now = K.mission_value(Q, lo, hi)
        hist[t % (delta_t + 1)] = v_now
        if t >= delta_t:
            v_old = hist[(t - delta_t) % (delta_t + 1)]
            if abs(v_now - v_old) < ratio * abs(v_now):
                return 1
        if t >= cap:
            return 2
    return 0


def dense_compiled_train(cfg: LearningConfig, seed: int, max_episodes: int | None = None,
                         seconds: float | None = None, chunk: int = 16, trace: list | None = None):
    """The LEM curriculum exactly as ``agent.train.train`` drives it, with dense traces. Stops after
    ``max_episodes`` episodes or once ``seconds`` of wall time have passed (checked every ``chunk``
    episodes). ``trace`` (a list) receives (episodes, steps) so far after every chunk. Returns
    (Q, episodes, steps)."""
    P, L = K.env_params(cfg), K.learn_params(cfg)
    Q = np.zeros((cfg.state.n_states, cfg.actions.n))
    E = np.zeros_like(Q)
    rng = K.new_rng(seed)
    delta_t = cfg.lem.delta_t
    cap = cfg.lem.cap_factor * delta_t
    eps = cfg.epsilon
    stats = np.zeros(4)
    progress = np.zeros(2, dtype=np.int64)
    hist = np.zeros(delta_t + 1)
    limit = max_episodes if max_episodes is not None else np.iinfo(np.int64).max
    deadline = time.perf_counter() + seconds if seconds is not None else math.inf
    for m in missions_for(cfg):
        if not m.reachable and cfg.lem.skip_empty:
            continue
        if progress[1] >= limit or time.perf_counter() >= deadline:
            break
        progress[0] = 0
        hist[0] = K.mission_value(Q, m.lo, m.hi)
        want = np.array(m.wanted, dtype=np.int64)
        while True:
            budget = int(min(chunk, limit - progress[1]))
            code = dense_lem_chunk(Q, E, P, L, want, m.lo, m.hi, delta_t, cap, hist, progress, budget,
                                   eps.floor, eps.amplitude, eps.tau_episodes, cfg.lem.max_start_tries,
                                   rng, stats)
            if trace is not None:
                trace.append((int(progress[1]), int(stats[1])))
            if code != 0 or progress[1] >= limit or time.perf_counter() >= deadline:
                break
    return Q, int(progress[1]), int(stats[1])


# --- the world alone -----------------------------------------------------------------------------------
@njit(nogil=True)
def env_loop(P, rng, n_steps, max_tries):
    """Step the world n_steps times with uniformly random actions, no learning; a new test-distribution
    start (``sample_start`` with every class free) after each terminal or timed-out episode, its cost
    included. Returns the number of episodes started."""
    start = np.empty(5)
    pose = np.empty(3)
    n_a = P.action_v.shape[0]
    t = P.max_steps  # start an episode on the first step
    episodes = 0
    tu = 0.0
    tv = 0.0
    for _ in range(n_steps):
        if t >= P.max_steps:
            K.sample_start(P, rng, -1, -1, -1, -1, max_tries, start)
            pose[0], pose[1], pose[2] = start[0], start[1], start[2]
            tu = start[3]
            tv = start[4]
            t = 0
            episodes += 1
        status, r, s = K.env_step(pose, K.rng_int(rng, n_a), tu, tv, P, rng)
        t += 1
        if status != K.RUNNING:
            t = P.max_steps
    return episodes


# --- timing ----------------------------------------------------------------------------------------------
class Clock:
    """Wall time and process CPU time (all threads) of a ``with`` block."""

    def __enter__(self) -> "Clock":
        self._w, self._c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall = time.perf_counter() - self._w
        self.cpu = time.process_time() - self._c


@dataclasses.dataclass
class Row:
    """One line of the result table."""

    key: str
    method: str
    steps: int
    episodes: int
    seconds: float  # wall time of the measured run(s) this row's rate comes from
    steps_per_s: float
    training_seconds: float  # one whole training: measured (ours) or estimated from the rate
    training_estimated: bool
    note: str = ""
    ratio_vs_dense_numpy: float = 0.0


def _cache_counts(dispatcher) -> tuple[int, int]:
    stats = getattr(dispatcher, "stats", None)
    if stats is None:
        return 0, 0
    return sum(stats.cache_hits.values()), sum(stats.cache_misses.values())


def cold_start_seconds(seed: int, episodes: int = 20) -> float | None:
    """Import + compile + ``episodes`` episodes in a fresh process with an empty numba cache."""
    code = ("import time; t = time.perf_counter()\n"
            "from agent.config import preset; from agent.train import train\n"
            f"train(preset('paper'), {seed}, max_episodes={episodes})\n"
            "print(time.perf_counter() - t)\n")
    with tempfile.TemporaryDirectory(prefix="odvs-numba-cold-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, NUMBA_NUM_THREADS="1",
                   PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
        try:
            out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                                 text=True, timeout=600, check=True)
            return float(out.stdout.strip().splitlines()[-1])
        except (subprocess.SubprocessError, ValueError, IndexError):
            return None


# --- the benchmark -----------------------------------------------------------------------------------------
def run(seconds: float = 15.0, seeds: int = 3, repeats: int = 2, quick: bool = False,
        cold: bool = True) -> dict:
    """Measure everything; returns the JSON-able result (``format_report`` renders it).

    seconds: wall-time budget of each dense baseline (the env loop gets a fifth of it).
    quick: tiny budgets and a 300-episode prefix instead of whole trainings (smoke test only)."""
    cfg = preset("paper")
    seed_list = list(range(max(1, seeds)))
    train_limit = 300 if quick else None  # None: the whole curriculum
    if quick:
        seconds, repeats, cold = min(seconds, 0.3), 1, False
    walls: list[float] = []
    cpus: list[float] = []

    def account(c: Clock) -> None:
        walls.append(c.wall)
        cpus.append(c.cpu)

    # 0. compile: cold (fresh process, empty cache), then the warm-up in this process.
    cold_s = cold_start_seconds(seed_list[0]) if cold else None
    with Clock() as c:
        train(cfg, seed_list[0], max_episodes=20)
    warmup_s = c.wall
    hits, misses = _cache_counts(K.lem_chunk)
    warm_source = "compiled" if misses else ("loaded from the disk cache" if hits else "unknown")
    with Clock() as c:  # the bench's own kernels (not cached): compile on a tiny call
        dense_compiled_train(cfg, seed_list[0], max_episodes=2)
        env_loop(K.env_params(cfg), K.new_rng(0), 10, cfg.lem.max_start_tries)
    bench_compile_s = c.wall

    # 1. ours: whole trainings, seeds x repeats interleaved.
    runs = []
    for rep in range(repeats):
        for seed in seed_list:
            with Clock() as c:
                r = train(cfg, seed, max_episodes=train_limit)
            account(c)
            runs.append({"seed": seed, "repeat": rep, "episodes": r.episodes, "steps": r.steps,
                         "seconds": r.seconds, "steps_per_s": r.steps / r.seconds, "cpu_seconds": c.cpu})
    med_rate = statistics.median(x["steps_per_s"] for x in runs)
    med_train = statistics.median(x["seconds"] for x in runs)
    seed0 = [x for x in runs if x["seed"] == seed_list[0]]
    whole_steps = int(statistics.median(x["steps"] for x in runs))
    ours = Row("ours", "ours: sparse traces, compiled (agent.train)", whole_steps,
               int(statistics.median(x["episodes"] for x in runs)), sum(x["seconds"] for x in runs), med_rate,
               med_train, False,
               f"median of {len(runs)} {'300-episode prefixes' if quick else 'whole trainings'}")

    # 2. dense compiled (this file), for the wall-time budget; its (episodes, steps) trace tells how many
    #    steps any prefix of the curriculum holds (every learner runs the same episodes).
    prefix: list[tuple[int, int]] = []
    with Clock() as c:
        q_dense, ep_dense, st_dense = dense_compiled_train(cfg, seed_list[0], seconds=seconds, trace=prefix)
    account(c)
    rate = st_dense / c.wall
    dense_row = Row("dense_compiled", "dense traces, compiled (numba, this bench)", st_dense, ep_dense, c.wall,
                    rate, whole_steps / rate, True, f"first {ep_dense} episodes of the curriculum")

    # 3. dense numpy (the reference learner, which takes an episode count): its rate on a probe gives
    #    the steps it can do in the budget, the prefix trace the episode count holding that many steps.
    probe = 5 if quick else 200
    with Clock() as c:
        _, _, st_probe = reference_train(cfg, seed_list[0], max_episodes=probe)
    want_steps = st_probe / max(c.wall, 1e-9) * seconds
    n_numpy = next((e for e, st in prefix if st >= want_steps), None)
    if n_numpy is None:  # beyond the compiled run: extrapolate at its mean episode length
        n_numpy = int(ep_dense * want_steps / max(st_dense, 1))
    n_numpy = max(probe, n_numpy)
    with Clock() as c:
        q_numpy, ep_numpy, st_numpy = reference_train(cfg, seed_list[0], max_episodes=n_numpy)
    account(c)
    rate = st_numpy / c.wall
    numpy_row = Row("dense_numpy", "dense traces, numpy (agent.reference)", st_numpy, ep_numpy, c.wall, rate,
                    whole_steps / rate, True, f"first {ep_numpy} episodes of the curriculum")

    # 4. the world alone.
    P = K.env_params(cfg)
    rng = K.new_rng(seed_list[0])
    per_call = 20_000 if quick else 200_000
    env_steps = env_eps = 0
    with Clock() as c:
        deadline = time.perf_counter() + max(0.05, seconds / 5)
        while time.perf_counter() < deadline:
            env_eps += env_loop(P, rng, per_call, cfg.lem.max_start_tries)
            env_steps += per_call
    account(c)
    env_row = Row("env_only", "env step only, compiled (random actions, no learning)", env_steps, env_eps,
                  c.wall, env_steps / c.wall, 0.0, True, "context: the world's own cost")

    rows = [ours, dense_row, numpy_row, env_row]
    for row in rows:
        row.ratio_vs_dense_numpy = row.steps_per_s / numpy_row.steps_per_s

    # Agreement: ours over each baseline's episode prefix (same seed) runs the same episodes.
    def agree(q_ref, episodes, steps, cutoff=None) -> dict:
        c2 = cfg if cutoff is None else dataclasses.replace(cfg, sarsa=dataclasses.replace(cfg.sarsa, trace_cutoff=cutoff))
        r = train(c2, seed_list[0], max_episodes=episodes)
        return {"episodes": episodes, "steps_baseline": steps, "steps_ours": r.steps,
                "max_abs_q_diff": float(np.max(np.abs(r.q - q_ref))), "identical": bool(np.array_equal(r.q, q_ref)),
                "trace_cutoff": c2.sarsa.trace_cutoff}

    agreement = {"dense_numpy": agree(q_numpy, ep_numpy, st_numpy),
                 "dense_numpy_exact": agree(q_numpy, ep_numpy, st_numpy, cutoff=0.0),
                 "dense_compiled": agree(q_dense, ep_dense, st_dense)}

    machine = {
        "cpu": _cpu_model(), "cores_available": _cores_available(), "cores_used": 1,
        "numba_threads_config": int(numba.config.NUMBA_NUM_THREADS),
        "cpu_time_over_wall": sum(cpus) / sum(walls) if sum(walls) > 0 else 0.0,
        "python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
        "platform": platform.platform(),
    }
    training = {"seed0_seconds": statistics.median(x["seconds"] for x in seed0),
                "median_seconds": med_train, "median_steps_per_s": med_rate, "whole": not quick,
                "seeds": seed_list, "repeats": repeats, "runs": runs}
    targets = {
        "ratio_vs_dense_numpy": {"target": TARGET_RATIO, "measured": ours.ratio_vs_dense_numpy,
                                 "met": ours.ratio_vs_dense_numpy >= TARGET_RATIO},
        "steps_per_s": {"target": TARGET_STEPS_PER_S, "measured": med_rate, "met": med_rate >= TARGET_STEPS_PER_S},
        "training_seconds_seed0": {"target": TARGET_TRAINING_S, "measured": training["seed0_seconds"],
                                   "met": (not quick) and training["seed0_seconds"] <= TARGET_TRAINING_S},
    }
    return {
        "benchmark": "odvs learning throughput", "preset": cfg.name, "quick": quick,
        "table_shape": [cfg.state.n_states, cfg.actions.n], "budget_seconds": seconds,
        "machine": machine, "note": NOISE_NOTE,
        "methods": [dataclasses.asdict(r) for r in rows],
        "training": training,
        "compile": {"cold_start_seconds": cold_s, "warmup_seconds": warmup_s, "warmup_source": warm_source,
                    "bench_kernels_compile_seconds": bench_compile_s},
        "agreement": agreement, "targets": targets,
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cores_available() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


# --- report --------------------------------------------------------------------------------------------------
def format_report(res: dict) -> str:
    m = res["machine"]
    n_s, n_a = res["table_shape"]
    out = [f"odvs learning throughput: preset {res['preset']!r}, Q-table {n_s} x {n_a}, one process"
           + ("  [QUICK: tiny budgets, not a measurement]" if res["quick"] else ""),
           f"CPU: {m['cpu']}; cores available: {m['cores_available']}; cores used: {m['cores_used']} "
           f"(single thread; numba threads configured: {m['numba_threads_config']}; "
           f"process CPU time / wall time = {m['cpu_time_over_wall']:.2f})",
           f"Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}",
           res["note"], ""]
    head = ("method", "steps/s", "x dense numpy", "steps", "episodes", "1 training")
    lines = []
    for r in res["methods"]:
        if r["key"] == "env_only":
            tr = "-"
        elif r["training_estimated"]:
            tr = f"{r['training_seconds']:.0f} s est."
        else:
            tr = f"{r['training_seconds']:.2f} s"
        lines.append((r["method"], f"{r['steps_per_s']:,.0f}", f"{r['ratio_vs_dense_numpy']:,.1f}x",
                      f"{r['steps']:,}", f"{r['episodes']:,}", tr))
    w = [max(len(x[i]) for x in [head] + lines) for i in range(len(head))]
    fmt = lambda row: "  ".join(c.ljust(w[0]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(row))
    out += [fmt(head), "  ".join("-" * x for x in w)] + [fmt(x) for x in lines]
    out.append("")
    for r in res["methods"]:
        out.append(f"  {r['key']}: {r['note']}; measured over {r['seconds']:.2f} s")
    t = res["training"]
    what = "whole first-agent training (full LEM curriculum)" if t["whole"] else "300-episode prefix"
    out += ["", f"{what}, seeds {t['seeds']} x {t['repeats']} repeat(s):"]
    for x in t["runs"]:
        out.append(f"  seed {x['seed']} #{x['repeat']}: {x['seconds']:.2f} s, {x['episodes']:,} episodes, "
                   f"{x['steps']:,} steps, {x['steps_per_s']:,.0f} steps/s")
    out.append(f"  seed {t['seeds'][0]} (median): {t['seed0_seconds']:.2f} s; median over all: "
               f"{t['median_seconds']:.2f} s, {t['median_steps_per_s']:,.0f} steps/s")
    cp = res["compile"]
    cold = f"{cp['cold_start_seconds']:.2f} s" if cp["cold_start_seconds"] is not None else "not measured"
    out += ["", "one-time numba compile (excluded above):",
            f"  cold start (fresh process, empty numba cache: import + compile + 20 episodes): {cold}",
            f"  warm-up in this process (20 episodes, kernel {cp['warmup_source']}): {cp['warmup_seconds']:.2f} s",
            f"  this bench's dense/env kernels (not cached): {cp['bench_kernels_compile_seconds']:.2f} s", "",
            "agreement (seed %d, same curriculum prefix; ours re-run over the baseline's episodes):" % t["seeds"][0]]
    for k, a in res["agreement"].items():
        out.append(f"  ours (trace_cutoff={a['trace_cutoff']:g}) vs {k.replace('_exact', '')}: {a['episodes']:,} episodes, "
                   f"steps {a['steps_ours']:,} vs {a['steps_baseline']:,}, max |dQ| = {a['max_abs_q_diff']:.3g}"
                   + (", identical" if a["identical"] else ""))
    tg = res["targets"]
    yn = lambda d: "met" if d["met"] else "NOT met"
    out += ["", "targets (measured, not asserted):",
            f"  >= {tg['ratio_vs_dense_numpy']['target']:.0f}x the dense numpy baseline: "
            f"{tg['ratio_vs_dense_numpy']['measured']:,.1f}x ({yn(tg['ratio_vs_dense_numpy'])})",
            f"  >= {tg['steps_per_s']['target']:,.0f} steps/s: {tg['steps_per_s']['measured']:,.0f} "
            f"({yn(tg['steps_per_s'])})",
            f"  one whole training (seed 0) <= {tg['training_seconds_seed0']['target']:.0f} s: "
            f"{tg['training_seconds_seed0']['measured']:.2f} s"
            + (f" ({yn(tg['training_seconds_seed0'])})" if res["training"]["whole"] else " (not a whole training)")]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.learning_throughput", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="wall-time budget of each dense baseline (default 15)")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1 for ours (default 3)")
    ap.add_argument("--repeats", type=int, default=2, help="whole trainings per seed (default 2)")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-start compile measurement")
    ap.add_argument("--quick", action="store_true", help="tiny budgets (smoke test, not a measurement)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args(argv)
    if a.seconds <= 0 or a.seeds < 1 or a.repeats < 1:
        ap.error("--seconds, --seeds and --repeats must be positive")
    res = run(seconds=a.seconds, seeds=a.seeds, repeats=a.repeats, quick=a.quick, cold=not a.no_cold)
    print(json.dumps(res) if a.json else format_report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
