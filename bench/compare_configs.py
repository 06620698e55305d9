"""Compare learning configurations over seeds, paired: the same seeds and test starts for every variant.

    python -m bench.compare_configs '{"NAME": {TOML-like overrides}, ...}' [SEEDS] [WORKERS]
           [--first-seed N] [--stream test|validation|fresh] [--baseline NAME] [--against JSON]
           [--markdown] [--json FILE]

Each value is a dict as ``agent.config.config_from_dict`` takes it (``{"preset": "paper", "sarsa":
{"lam": 0.5}}``); every configuration trains the same SEEDS seeds (FIRST..FIRST+SEEDS-1) and is
scored on the same 2000 starts (their headings as the configuration's ``evaluation.test_heading``,
uniform on the floor by default). One line per variant: mean episodes, mean success with its 95%
confidence interval (Student t), the sample SD, the worst seed, the mean failure counts, and the
comparison with its baseline: the mean paired difference with its 95% interval and the two-sided
paired t test (``scipy.stats.ttest_rel``, seed against seed) with its p-value, Holm-adjusted over
the comparisons of the run. A variant is called better or worse only when p < 0.05 (``agent.stats``).

The baseline is ``--baseline NAME`` (default: the first variant); ``--against '{"B": "A"}'`` compares
variant B with variant A instead. ``--stream validation`` scores on the validation starts instead
of the test starts, ``--first-seed`` moves to seeds never used before: a choice made on one set of
seeds and starts is confirmed on others. This is how the ``tuned`` preset was chosen and checked
(docs/tuning.md); ``--markdown`` prints the table that page shows.
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from agent.config import config_from_dict
from agent.stats import SIGNIFICANCE, holm, paired_test, summarize
from agent.train import TEST_SEED, VALIDATION_SEED, evaluate, train

FRESH_SEED = 0x0D5_5005  # starts that no training, checkpoint or report uses
STREAMS = {"test": TEST_SEED, "validation": VALIDATION_SEED, "fresh": FRESH_SEED}
FAILURES = ("left_view", "hit_tripod", "timeout")


def run_variant(over: dict, name: str, seeds: range, workers: int, stream_seed: int) -> dict:
    """Train and score one configuration on every seed: per-seed figures and their summary."""
    cfg = config_from_dict(over, source=name)

    def run(seed):
        r = train(cfg, seed)
        e = evaluate(r.q, cfg, 2000, stream_seed)
        return r.episodes, e.success_rate, e.outcomes

    t = time.time()
    with ThreadPoolExecutor(workers) as ex:
        res = list(ex.map(run, seeds))
    s = [x[1] for x in res]
    summ = summarize(s)
    return {"name": name, "seeds": len(res), "seed_list": list(seeds), "test_heading": cfg.evaluation.test_heading,
            "episodes": [x[0] for x in res], "success": s,
            "episodes_mean": float(np.mean([x[0] for x in res])), "success_mean": summ.mean,
            "success_sd": summ.sd, "success_ci95": None if summ.ci_low is None else [summ.ci_low, summ.ci_high],
            "success_min": min(s),
            "fails_mean": {k: float(np.mean([x[2][k] for x in res])) for k in FAILURES},
            "seconds": time.time() - t}


def compare(variants: dict, seeds: int = 5, workers: int = 1, first_seed: int = 0,
            stream_seed: int = TEST_SEED, baseline: str | None = None, against: dict | None = None,
            quiet: bool = False) -> list[dict]:
    """Every variant on the same seeds and starts; each row has ``vs`` (its baseline's name or None)
    and ``paired`` (``agent.stats.Paired.to_dict()`` plus ``p_holm``) when it has a baseline."""
    names = list(variants)
    baseline = names[0] if baseline is None else baseline
    against = dict(against or {})
    for b, a in list(against.items()) + [("--baseline", baseline)]:
        if a not in variants or (b != "--baseline" and b not in variants):
            raise ValueError(f"compare: unknown variant in {b!r} -> {a!r}; known: {', '.join(names)}")
    rows = {}
    for name in names:
        rows[name] = row = run_variant(variants[name], name, range(first_seed, first_seed + seeds), workers,
                                       stream_seed)
        if not quiet:
            f = row["fails_mean"]
            ci = row["success_ci95"]
            print(f"{name:28s} episodes {row['episodes_mean']:8.0f}  success {100 * row['success_mean']:6.2f} "
                  + (f"[{100 * ci[0]:.2f}, {100 * ci[1]:.2f}]  sample SD {100 * row['success_sd']:4.2f}  " if ci else "")
                  + f"min {100 * row['success_min']:5.1f}  failures: left view {f['left_view']:.0f}, "
                  f"tripod {f['hit_tripod']:.0f}, timeout {f['timeout']:.0f} ({row['seconds']:.0f} s)", flush=True)
    pairs = [(n, against.get(n, baseline)) for n in names if against.get(n, baseline) != n]
    if seeds >= 2:
        tests = {n: paired_test(rows[n]["success"], rows[b]["success"]).to_dict() for n, b in pairs}
        adjusted = holm([tests[n]["p"] for n, _ in pairs]) if pairs else []
        for (n, b), p_holm in zip(pairs, adjusted):
            rows[n]["vs"], rows[n]["paired"] = b, {**tests[n], "p_holm": p_holm}
    for n in names:
        rows[n].setdefault("vs", None)
    if not quiet:
        for n, b in pairs:
            d = rows[n].get("paired")
            if d:
                print(f"{n:28s} vs {b}: {100 * d['diff']:+.2f} points [{100 * d['diff_ci_low']:+.2f}, "
                      f"{100 * d['diff_ci_high']:+.2f}], paired t p = {d['p']:.3g} (Holm {d['p_holm']:.3g}): "
                      f"{d['verdict']}", flush=True)
    return [rows[n] for n in names]


def markdown(rows: list[dict], overrides: dict | None = None) -> str:
    """The comparison as docs/tuning.md shows it."""
    lines = ["| name | seeds | episodes | success %, mean [95% CI] | sample SD | worst % | "
             "failures (view/tripod/timeout) | against | difference, points [95% CI] | p (paired t) | p (Holm) | "
             f"verdict (p < {SIGNIFICANCE:g}) |", "|" + "---|" * 12]
    for r in rows:
        ci, f, d = r["success_ci95"], r["fails_mean"], r.get("paired")
        succ = f"{100 * r['success_mean']:.2f}" + (f" [{100 * ci[0]:.2f}, {100 * ci[1]:.2f}]" if ci else "")
        cmp = ("- | - | - | - | baseline" if d is None else
               f"{r['vs']} | {100 * d['diff']:+.2f} [{100 * d['diff_ci_low']:+.2f}, {100 * d['diff_ci_high']:+.2f}] | "
               f"{_p(d['p'])} | {_p(d['p_holm'])} | {'**' + d['verdict'] + '**' if d['verdict'] != 'not shown' else 'not shown'}")
        sd = "-" if r["success_sd"] is None else f"{100 * r['success_sd']:.2f}"
        lines.append(f"| {r['name']} | {r['seeds']} | {r['episodes_mean']:,.0f} | {succ} | {sd} | "
                     f"{100 * r['success_min']:.1f} | {f['left_view']:.0f} / {f['hit_tripod']:.0f} / "
                     f"{f['timeout']:.0f} | {cmp} |")
    return "\n".join(lines)


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description="Compare learning configurations over seeds, paired.")
    ap.add_argument("variants", help='JSON: {"NAME": {overrides}, ...}')
    ap.add_argument("seeds", nargs="?", type=int, default=5)
    ap.add_argument("workers", nargs="?", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--stream", choices=tuple(STREAMS), default="test",
                    help="which starts score the runs: the report's test starts, the validation starts, or a "
                         "third set used by neither")
    ap.add_argument("--baseline", help="the variant every other one is compared with (default: the first)")
    ap.add_argument("--against", default="{}", help='JSON: {"VARIANT": "ITS BASELINE", ...} for other pairs')
    ap.add_argument("--markdown", action="store_true", help="also print the comparison as a markdown table")
    ap.add_argument("--json", metavar="FILE", help="write the rows (per-seed figures included) as JSON")
    a = ap.parse_args()
    out = compare(json.loads(a.variants), a.seeds, a.workers, a.first_seed, STREAMS[a.stream], a.baseline,
                  json.loads(a.against))
    if a.markdown:
        print("\n" + markdown(out))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
