"""How many robots does the learnt policy lose from a start at the rim of the view, with and without
the rim turn (``agent.episode.RimTurn`` and ``rim_turn_action``, ``OnlineConfig.rim_turn_*``)?

    .venv/bin/python -m bench.rim_turn [--tests 2000] [--policy docs/first_agent_best.npz] [--json]

A live agent starts an episode wherever the robot is: a new holder that took over because its
predecessor died mid-route often has the robot in its outermost zone Z5, where one state
spans about 1.2 m of floor. The script runs the greedy policy in the Gymnasium environment
(``odvs/VisionAgent-v0``, the kernel's dynamics and reward) from the same seeded starts twice, side
by side: the policy alone, and the rim turn first (the live agent's own ``RimTurn``: while the
robot lies in the band inside the rim and heads out, the slowest, sharpest-turning action inwards,
in the direction of its first step, at most ``rim_turn_max_steps`` steps, then the policy). Start
sets, each with a target at 60-180 px from the image centre (where the load test's goals lie):

* ``Z5``: the robot anywhere in the outermost zone (210-240 px), any heading;
* ``outer 15 px``: 225-240 px, any heading;
* ``outer 10 px, heading out``: 230-240 px, heading within 90 deg of the outward radial;
* ``test distribution``: SPEC section 3's starts (the paper's 200-test figure is over these).

It prints, per set, successes and robots lost (left the view) with and without the turn, their
ratio, and the mean steps of the successful episodes.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
POLICY = ROOT / "docs" / "first_agent_best.npz"

# (name, robot radius range px, |phi| max rad) ; None: the environment's own test distribution
START_SETS = (("Z5", (210.0, 239.5), math.pi), ("outer 15 px", (225.0, 239.5), math.pi),
              ("outer 10 px, heading out", (230.0, 239.5), math.pi / 2), ("test distribution", None, None))


@dataclass(frozen=True)
class RimTurnBench:
    tests: int = 2000  # starts per set
    target_min_px: float = 60.0
    target_max_px: float = 180.0
    seed: int = 7


def episode(env, q: np.ndarray, options: dict | None, seed: int, turn=None, turn_sign: int = 1) -> tuple[str, int]:
    """(outcome, steps) of one greedy episode from the start ``options`` (None: the test
    distribution), with the rim turn first when ``turn`` (an ``agent.episode.RimTurn``, the live
    agent's own sequencing) is given; ``turn_sign``: which way the image turns for w > 0."""
    s, info = env.reset(seed=seed, options=options)
    turning = turn is not None
    if turning:
        turn.reset()
    tu, tv = info["target"]
    r_target = math.hypot(tu - env.config.camera.cx, tv - env.config.camera.cy)
    term = trunc = False
    while not (term or trunc):
        a = turn.next(info["r_robot"], info["phi"], turn_sign, r_target) if turning else None
        if a is None:
            turning = False
            a = int(np.argmax(q[s]))
        s, _, term, trunc, info = env.step(a)
    return info["outcome"], info["steps"]


def run(cfg: RimTurnBench, policy: str | Path = POLICY) -> dict:
    import gymnasium

    import agent.gym_env  # noqa: F401  (registers the environment)
    from agent.config import preset
    from agent.episode import RimTurn
    from agent.online import OnlineConfig
    from agent.policy_file import load_policy

    lcfg = preset("paper")
    online = OnlineConfig()
    q = load_policy(policy, expected_layout=lcfg.layout_id).q
    env = gymnasium.make("odvs/VisionAgent-v0", config=lcfg).unwrapped

    turn = RimTurn(lcfg, online)  # this camera is not mirrored: turn_sign 1

    out = {"config": asdict(cfg), "online": {k: getattr(online, k) for k in
                                              ("rim_turn_band_px", "rim_turn_until_deg", "rim_turn_max_steps")},
           "policy": str(policy), "sets": {}}
    for name, radii, phi_max in START_SETS:
        rng = np.random.default_rng(cfg.seed)
        starts = []
        for _ in range(cfg.tests):
            if radii is None:
                starts.append(None)
                continue
            r, az = rng.uniform(*radii), rng.uniform(-math.pi, math.pi)
            hd = az + rng.uniform(-phi_max, phi_max)
            rt, azt = rng.uniform(cfg.target_min_px, cfg.target_max_px), rng.uniform(-math.pi, math.pi)
            cx, cy = lcfg.camera.cx, lcfg.camera.cy
            starts.append({"robot": (cx + r * math.cos(az), cy + r * math.sin(az), hd),
                           "target": (cx + rt * math.cos(azt), cy + rt * math.sin(azt))})
        row = {}
        for label, rim in (("policy alone", None), ("rim turn first", turn)):
            outcomes, steps = {}, []
            for i, opt in enumerate(starts):
                o, n = episode(env, q, opt, cfg.seed * 100_000 + i, rim)
                outcomes[o] = outcomes.get(o, 0) + 1
                if o == "success":
                    steps.append(n)
            row[label] = {"outcomes": outcomes, "success": outcomes.get("success", 0),
                          "left_view": outcomes.get("left_view", 0),
                          "mean_steps_success": round(float(np.mean(steps)), 1) if steps else None}
        a, b = row["policy alone"]["left_view"], row["rim turn first"]["left_view"]
        row["lost_ratio_turn_vs_alone"] = round(b / a, 3) if a else None
        out["sets"][name] = row
    return out


def format_report(res: dict) -> str:
    n = res["config"]["tests"]
    lines = [f"rim turn (band {res['online']['rim_turn_band_px']:g} px, until |phi| >= "
             f"{res['online']['rim_turn_until_deg']:g} deg, at most {res['online']['rim_turn_max_steps']} steps); "
             f"greedy policy {Path(res['policy']).name}; {n} seeded starts per set, the same for both",
             f"{'starts':28} {'':16} {'success':>8} {'lost':>6} {'lost %':>7} {'steps':>6}"]
    for name, row in res["sets"].items():
        for label in ("policy alone", "rim turn first"):
            r = row[label]
            lines.append(f"{name:28} {label:16} {r['success']:>8} {r['left_view']:>6} "
                         f"{100.0 * r['left_view'] / n:>6.1f}% {r['mean_steps_success']!s:>6}")
        lines.append(f"{'':28} lost with the turn / lost alone: {row['lost_ratio_turn_vs_alone']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tests", type=int, default=RimTurnBench.tests, help="starts per set")
    p.add_argument("--policy", default=str(POLICY), help="the greedy policy (a policy file)")
    p.add_argument("--out", default=None, help="write the JSON result here")
    p.add_argument("--json", action="store_true", help="print the JSON result instead of the report")
    a = p.parse_args(argv)
    if a.tests < 1:
        p.error("--tests must be >= 1")
    res = run(RimTurnBench(tests=a.tests), a.policy)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1, sort_keys=True))
    print(json.dumps(res, indent=1) if a.json else format_report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
