"""The paper's experiments, reproduced: first agent, parameter study, knowledge transfer T1-T6.

``run_experiments(SIZES[name], out_dir)`` runs every training of one size in parallel threads (the
compiled kernel releases the GIL), then writes ``results.json`` (rows and series), ``results.md``
(the table with the paper's numbers beside ours) and the PNG figures (``agent.figures``).

What is measured, per training seed: learning episodes; greedy success on the 2000 test episodes of
``TEST_SEED`` (and on their first 200, the paper's figure), their headings uniform on the floor
(SPEC section 3), and on the same 2000 starts with image-uniform headings (the older figures'
measure) beside it; for transfer, the jumpstart (the copied table on the new camera before
anything) and the learning curve on the validation stream, from which the episodes to reach 90%
and 95% are read.

Across seeds every table gives the mean with its 95% confidence interval (Student t) and the sample
SD (``agent.stats``). The paper preset's first agent is also scored under both heading measures on
``HEADING_SEEDS`` seeds, compared seed by seed (``heading_comparison``; alone:
``python -m bench.heading_measures``).
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from . import kernel as K
from .config import SCENARIOS, LearningConfig, preset, scenario_config
from .stats import SIGNIFICANCE, paired_test, summarize
from .train import VALIDATION_SEED, evaluate, train
from .sizes import Size
from .transfer import relearn

TRANSFER_SCENARIOS = ("T1", "T2", "T3", "T4", "T5", "T6")

# Seeds of the paper preset's first agent scored under both test-heading measures, by size (others:
# the first agent's seeds). The difference is about 0.6 points against a spread of about 2 points
# over seeds: 40 seeds give each mean a 95% interval of about +-0.65 points and the paired
# difference one of about +-0.14 (docs/results.md, "Test heading").
HEADING_SEEDS = {"paper": 40}

# The paper's own numbers (SPEC section 5), shown beside ours.
PAPER = {
    ("first", "paper"): {"episodes": "16,400 (best run 16,100)", "success_200": "95% (best run 98.5%)"},
    ("T1", "paper-relearn"): {"episodes": "14,000-15,400", "success_200": "> 91%, best 97.5%"},
    ("T2", "paper-relearn"): {"episodes": "14,000-15,400", "success_200": "> 91%, best 97%"},
    ("T1", "zero"): {"episodes": "comparable", "success_200": "comparable"},
    ("T2", "zero"): {"episodes": "comparable", "success_200": "comparable"},
}


# Sample paths (paper Figs. 11-15): robot (u, v, image heading) and target (u, v), in pixels.
SAMPLE_STARTS = (
    ((175.0, 240.0, 0.0), (450.0, 250.0)),  # across the tripod: the obstacle must be avoided
    ((150.0, 330.0, -1.2), (470.0, 120.0)),  # far target: fast first, slow at the end
    ((545.0, 240.0, 1.2), (430.0, 330.0)),  # starting in Z5 heading along the rim: keep in view
)


# --- one training, as a job ----------------------------------------------------------------------
def _with_curve(cfg: LearningConfig, size: Size) -> LearningConfig:
    if cfg.evaluation.checkpoint_every:
        return cfg
    return replace(cfg, evaluation=replace(cfg.evaluation, checkpoint_every=size.curve_every,
                                           checkpoint_tests=size.curve_tests))


def _scores(q: np.ndarray, cfg: LearningConfig) -> dict:
    """Success on the 2000 test starts (and their first 200) under the config's test heading, and on
    the same starts under each heading measure by name."""
    ev = evaluate(q, cfg)
    out = {"success": ev.success_rate, "success_200": ev.success_200, f"success_{ev.heading}": ev.success_rate}
    for h in K.HEADING_MEASURES:
        if h != ev.heading:
            out[f"success_{h}"] = evaluate(q, cfg, heading=h).success_rate
    return out


def _job_first(cfg: LearningConfig, seed: int, keep_q: bool) -> dict:
    tr = train(cfg, seed)
    out = {"seed": seed, "episodes": tr.episodes, "steps": tr.steps, "seconds": tr.seconds, **_scores(tr.q, cfg),
           "curve": [[c.episode, c.success] for c in tr.curve],
           "missions_empty_skipped": tr.missions_empty_skipped, "missions_capped": tr.missions_capped,
           "missions_unsampleable": tr.missions_unsampleable, "missions_run": tr.missions_run,
           "polish_episodes": tr.polish_episodes,
           "shifted_at_delta_t": sum(e == cfg.lem.delta_t for e in tr.mission_episodes)}
    if keep_q:
        out["q"] = tr.q
        out["validation_2000"] = evaluate(tr.q, cfg, 2000, VALIDATION_SEED).success_rate
    return out


def _job_transfer(q_src: np.ndarray, cfg: LearningConfig, seed: int, keep_q: bool, size: Size) -> dict:
    # If the copy is judged not to fit, learning from zero is measured like the control (same curve).
    zero_cfg = _with_curve(replace(preset("paper"), camera=cfg.camera, robot=cfg.robot), size)
    res = relearn(q_src, cfg, seed, zero_cfg=zero_cfg)
    out = {"seed": seed, "episodes": res.episodes_total, "steps": res.train.steps,
           "seconds": res.train.seconds, **_scores(res.train.q, cfg), "jumpstart": res.jumpstart, "adopted": res.adoption.choice,
           "probe_success": res.adoption.probe_success, "best_episode": res.train.best_episode,
           "curve": [[c.episode, c.success] for c in res.train.curve]}
    if keep_q:
        out["q"] = res.train.q
    return out


def score_run(cfg: LearningConfig, seed: int) -> dict:
    """Train one seed from zero and score its table (``_scores``): the parameter study's job."""
    tr = train(cfg, seed)
    return {"seed": seed, "episodes": tr.episodes, **_scores(tr.q, cfg), "seconds": tr.seconds}


def _run_jobs(jobs: list[tuple[str, Callable[[], dict]]], workers: int, progress: bool) -> dict[str, list[dict]]:
    """Run (group, job) pairs in threads; results grouped, in seed order."""
    results: dict[str, list[dict]] = {}
    bar = None
    if progress:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        bar = Progress(TextColumn("experiment"), BarColumn(), MofNCompleteColumn(), TextColumn("trainings"),
                       TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), console=Console(stderr=True))
        bar.start()
        task = bar.add_task("run", total=len(jobs))
    try:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            futures = {ex.submit(fn): group for group, fn in jobs}
            for f in as_completed(futures):
                results.setdefault(futures[f], []).append(f.result())
                if bar is not None:
                    bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
    for rows in results.values():
        rows.sort(key=lambda r: r["seed"])
    return results


# --- aggregation -----------------------------------------------------------------------------------
def _mean(xs):
    xs = [x for x in xs if x is not None]
    return summarize(xs).mean if xs else None


def _stats(prefix: str, xs) -> dict:
    """``prefix_mean``, ``prefix_sd`` (sample SD, ddof = 1; None for one value) and ``prefix_ci95``
    ([low, high], Student t; None for one value) over the seeds' values."""
    xs = [x for x in xs if x is not None]
    if not xs:
        return {f"{prefix}_mean": None, f"{prefix}_sd": None, f"{prefix}_ci95": None}
    s = summarize(xs)
    return {f"{prefix}_mean": s.mean, f"{prefix}_sd": s.sd,
            f"{prefix}_ci95": None if s.ci_low is None else [s.ci_low, s.ci_high]}


def _success_stats(runs: list[dict]) -> dict:
    out = {**_stats("episodes", [r["episodes"] for r in runs]), **_stats("success", [r["success"] for r in runs]),
           **_stats("success_200", [r["success_200"] for r in runs])}
    for h in K.HEADING_MEASURES:
        if all(f"success_{h}" in r for r in runs):
            out.update(_stats(f"success_{h}", [r[f"success_{h}"] for r in runs]))
    return out


def episodes_to(curve: list[list[float]], level: float) -> int | None:
    """First checkpoint episode at which the validation success reached ``level``."""
    for episode, success in curve:
        if success >= level - 1e-12:
            return int(episode)
    return None


def _mean_curve(runs: list[dict]) -> list[list[float]]:
    """Checkpoints averaged across seeds at the episodes all seeds share (curves are ragged at the end):
    [episode, mean, sample SD] rows."""
    by_ep: dict[int, list[float]] = {}
    for r in runs:
        for ep, s in r["curve"]:
            by_ep.setdefault(int(ep), []).append(s)
    n = len(runs)
    return [[ep, summarize(v).mean, summarize(v).sd if len(v) > 1 else 0.0]
            for ep, v in sorted(by_ep.items()) if len(v) == n]


def _row(experiment: str, scenario: str, preset_name: str, cfg: LearningConfig, start: str,
         runs: list[dict]) -> dict:
    to90 = [episodes_to(r["curve"], 0.90) for r in runs] if runs and "curve" in runs[0] else []
    to95 = [episodes_to(r["curve"], 0.95) for r in runs] if runs and "curve" in runs[0] else []
    row = {
        "experiment": experiment, "scenario": scenario, "preset": preset_name, "height_m": cfg.camera.height_m,
        "start": start, "seeds": len(runs), "test_heading": cfg.evaluation.test_heading, **_success_stats(runs),
        "success_min": min(r["success"] for r in runs), "success_max": max(r["success"] for r in runs),
        "episodes_to_90": _mean(to90), "reached_90": sum(x is not None for x in to90),
        "episodes_to_95": _mean(to95), "reached_95": sum(x is not None for x in to95),
        "seconds_mean": _mean([r.get("seconds") for r in runs]),
        "per_seed": [{k: r[k] for k in ("seed", "episodes", "success", "success_200", "success_floor", "success_image")
                      if k in r} for r in runs],
    }
    if "jumpstart" in runs[0]:
        row["jumpstart_success"] = _mean([r["jumpstart"] for r in runs])
        choices: dict[str, int] = {}
        for r in runs:
            choices[r["adopted"]] = choices.get(r["adopted"], 0) + 1
        row["adopted"] = choices
    if "missions_empty_skipped" in runs[0]:
        row["missions_empty_skipped"] = runs[0]["missions_empty_skipped"]
        row["missions_capped_mean"] = _mean([r["missions_capped"] for r in runs])
        row["missions_unsampleable_mean"] = _mean([r["missions_unsampleable"] for r in runs])
        row["missions_run_mean"] = _mean([r["missions_run"] for r in runs])
        row["polish_episodes"] = runs[0]["polish_episodes"]
        row["missions_shifted_at_delta_t_mean"] = _mean([r["shifted_at_delta_t"] for r in runs])
        curriculum = [r["episodes"] - r["polish_episodes"] for r in runs]
        row["episodes_per_mission_mean"] = _mean([c / r["missions_run"] for c, r in zip(curriculum, runs)])
    paper = PAPER.get((scenario, preset_name if start != "zero" or scenario == "first" else "zero"))
    if paper:
        row["paper"] = paper
    return row


def _study_entry(cfg: LearningConfig, runs: list[dict]) -> dict:
    return {"delta_t": cfg.lem.delta_t, "alpha": cfg.sarsa.alpha, "gamma": cfg.sarsa.gamma, "lam": cfg.sarsa.lam,
            "seeds": len(runs), "test_heading": cfg.evaluation.test_heading, **_success_stats(runs),
            "seconds_total": sum(r["seconds"] for r in runs)}


def heading_comparison(runs: list[dict], cfg: LearningConfig) -> dict:
    """One preset's runs scored under both test-heading measures (each run carries ``success_floor``
    and ``success_image`` on the same 2000 starts): the mean, 95% CI and sample SD of each, and the
    seed-paired t test of floor against image."""
    floor, image = [r["success_floor"] for r in runs], [r["success_image"] for r in runs]
    out = {"preset": cfg.name, "seeds": len(runs), "seed_first": min(r["seed"] for r in runs),
           "seed_last": max(r["seed"] for r in runs), **_stats("episodes", [r["episodes"] for r in runs]),
           **_stats("success_floor", floor), **_stats("success_image", image)}
    if len(runs) >= 2:
        out["floor_vs_image"] = paired_test(floor, image).to_dict()
    return out


def heading_markdown(h: dict, command: str) -> list[str]:
    """The heading comparison as a small table, with the command that reproduces it."""
    lines = [f"`{command}`", "",
             f"Preset `{h['preset']}`, first agent at 1.8 m, seeds {h['seed_first']}-{h['seed_last']} ({h['seeds']} "
             f"seeds), {_num(h['episodes_mean'])} episodes on average; the same 2000 test starts (positions and "
             "targets) under both measures, only the heading drawn differently.", "",
             "| test heading | seeds | success %, mean [95% CI] | sample SD |", "|---|---|---|---|"]
    for name, key in (("uniform on the floor (SPEC)", "success_floor"), ("uniform in the image (older figures)",
                                                                          "success_image")):
        lines.append(f"| {name} | {h['seeds']} | {_ci(h[key + '_mean'], h[key + '_ci95'])} | {_sd(h[key + '_sd'])} |")
    d = h.get("floor_vs_image")
    if d:
        verdict = {"better": "floor-uniform scores higher", "worse": "floor-uniform scores lower",
                   "not shown": "no difference shown"}[d["verdict"]]
        lines += ["", f"Floor minus image, paired by seed: {100 * d['diff']:+.2f} points "
                  f"[{100 * d['diff_ci_low']:+.2f}, {100 * d['diff_ci_high']:+.2f}], paired t test p {_p(d['p'])} "
                  f"({verdict} at p < {d['significance']:g})."]
    return lines


def _paths(q: np.ndarray, cfg: LearningConfig) -> list[dict]:
    P = K.env_params(cfg)
    out = []
    buf = np.empty((cfg.reward.max_steps + 2, 4))
    for (u, v, hd), (tu, tv) in SAMPLE_STARTS:
        x, y, psi = K.unproject(u, v, hd, P)
        n, status = K.greedy_path(np.ascontiguousarray(q), P, x, y, psi, tu, tv, K.new_rng(0), buf)
        out.append({"target": [tu, tv], "path": buf[:n].tolist(), "outcome": K.OUTCOME_NAMES[status],
                    "steps": int(n - 1)})
    return out


# --- the whole run ---------------------------------------------------------------------------------
def run_experiments(size: Size, out_dir: Path, workers: int = 2, progress: bool = True,
                    command: str = "") -> dict:
    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    first_cfg = {p: _with_curve(preset(p), size) for p in size.first_presets}

    timing: dict[str, float] = {}
    # 1. the parameter study (paper Figs. 5-10), timed on its own
    jobs: list[tuple[str, Callable[[], dict]]] = []
    study_cfgs: dict[str, LearningConfig] = {}
    base = preset("paper")
    for dt in size.delta_t_grid:
        study_cfgs[f"delta_t/{dt}"] = replace(base, lem=replace(base.lem, delta_t=dt))
    for lam in size.lambdas:
        for a in size.alphas:
            study_cfgs[f"alpha_lambda/{a}/{lam}"] = replace(base, sarsa=replace(base.sarsa, alpha=a, lam=lam))
    for g in size.gammas:
        for a in size.alphas:
            study_cfgs[f"alpha_gamma/{a}/{g}"] = replace(base, sarsa=replace(base.sarsa, alpha=a, gamma=g, lam=0.1))
    # A configuration shown in two figures (gamma 0.95, lambda 0.1) is trained once.
    unique: dict[tuple, str] = {}
    for key, cfg in study_cfgs.items():
        ident = (cfg.lem.delta_t, cfg.sarsa.alpha, cfg.sarsa.gamma, cfg.sarsa.lam)
        if ident in unique:
            continue
        unique[ident] = key
        n = size.delta_t_seeds if key.startswith("delta_t") else size.triplet_seeds
        for seed in range(n):
            jobs.append((key, lambda cfg=cfg, seed=seed: score_run(cfg, seed)))
    t = time.perf_counter()
    res = _run_jobs(jobs, workers, progress)
    timing["parameter_study_s"] = time.perf_counter() - t
    timing["parameter_study_trainings"] = len(jobs)

    # 2. the first agent, with learning curves
    jobs = []
    for p, cfg in first_cfg.items():
        for seed in range(size.first_seeds):
            jobs.append((f"first/{p}", lambda cfg=cfg, seed=seed, p=p: _job_first(cfg, seed, keep_q=(p == "paper"))))
    # The paper preset under both test headings on more seeds: the first agent's own seeds, then more.
    n_heading = max(size.first_seeds, HEADING_SEEDS.get(size.name, 0)) if "paper" in first_cfg else 0
    for seed in range(size.first_seeds, n_heading):
        jobs.append(("heading/paper", lambda seed=seed: score_run(first_cfg["paper"], seed)))
    t = time.perf_counter()
    res.update(_run_jobs(jobs, workers, progress))
    timing["first_agent_s"] = time.perf_counter() - t

    # The transferred policy: the paper preset's best run, chosen on the validation stream.
    src = max(res["first/paper"], key=lambda r: (r["validation_2000"], -r["seed"]))
    q_src = src["q"]
    from protocol.policy_record import make_record
    heading = first_cfg["paper"].evaluation.test_heading
    src_rec = make_record(q_src, first_cfg["paper"].layout_id, episodes=src["episodes"],
                          episodes_total=src["episodes"], success=src["success"], success_tests=2000,
                          camera_height_m=1.8, preset="paper", seed=src["seed"], created_unix=0.0,
                          notes={"test_heading": heading})
    from .policy_file import save_policy
    save_policy(out_dir / "first_agent_best.npz", src_rec)

    # 3. transfer T1-T6: re-learning from the copy, and learning from zero as the control
    jobs = []
    for sc in TRANSFER_SCENARIOS:
        for p in size.transfer_presets:
            cfg = scenario_config(preset(p), sc)
            for seed in range(size.transfer_seeds):
                jobs.append((f"{sc}/{p}", lambda cfg=cfg, seed=seed: _job_transfer(q_src, cfg, seed, seed == 0, size)))
        zcfg = _with_curve(scenario_config(preset("paper"), sc), size)
        for seed in range(size.transfer_seeds):
            jobs.append((f"{sc}/zero", lambda cfg=zcfg, seed=seed: _job_first(cfg, seed, keep_q=False)))
    t = time.perf_counter()
    res.update(_run_jobs(jobs, workers, progress))
    timing["transfer_s"] = time.perf_counter() - t

    # 4. rows, series, paths
    rows = []
    for p, cfg in first_cfg.items():
        rows.append(_row("first-agent", "first", p, cfg, "zero", res[f"first/{p}"]))
    for sc in TRANSFER_SCENARIOS:
        zero_cfg = scenario_config(preset("paper"), sc)
        zrow = _row("control-from-zero", sc, "paper", zero_cfg, "zero", res[f"{sc}/zero"])
        z_final = _mean([r["curve"][-1][1] for r in res[f"{sc}/zero"]])
        for p in size.transfer_presets:
            cfg = scenario_config(preset(p), sc)
            row = _row("transfer", sc, p, cfg, src_rec.policy_id, res[f"{sc}/{p}"])
            reach = [episodes_to(r["curve"], z_final) for r in res[f"{sc}/{p}"]]
            row["zero_final_validation"] = z_final
            row["episodes_to_zero_final"] = _mean(reach)
            row["reached_zero_final"] = sum(x is not None for x in reach)
            row["zero_episodes_mean"] = zrow["episodes_mean"]
            if row["episodes_to_zero_final"] is not None and zrow["episodes_mean"]:
                row["fraction_of_zero_episodes"] = row["episodes_to_zero_final"] / zrow["episodes_mean"]
            row["ends_at_or_above_jumpstart"] = sum(r["success"] >= r["jumpstart"] for r in res[f"{sc}/{p}"])
            rows.append(row)
        rows.append(zrow)
    study = {"delta_t": [], "alpha_lambda": [], "alpha_gamma": []}
    for key, cfg in study_cfgs.items():
        ident = (cfg.lem.delta_t, cfg.sarsa.alpha, cfg.sarsa.gamma, cfg.sarsa.lam)
        study[key.split("/")[0]].append(_study_entry(cfg, res[unique[ident]]))
    curves = {f"first/{p}": _mean_curve(res[f"first/{p}"]) for p in first_cfg}
    for sc in TRANSFER_SCENARIOS:
        for p in size.transfer_presets + ("zero",):
            curves[f"{sc}/{p}"] = _mean_curve(res[f"{sc}/{p}"])
    paths = {"first": _paths(q_src, first_cfg["paper"])}
    for sc in ("T1", "T2"):
        rl = next((r for r in res.get(f"{sc}/paper-relearn", []) if "q" in r), None)
        if rl is not None:
            cfg = scenario_config(preset("paper-relearn"), sc)
            paths[f"{sc}/before"] = _paths(q_src, cfg)
            paths[f"{sc}/after"] = _paths(rl["q"], cfg)
    heading_rows = None
    if "paper" in first_cfg:
        heading_rows = heading_comparison(res["first/paper"] + res.get("heading/paper", []), first_cfg["paper"])
    seconds = time.perf_counter() - t0
    results = {
        "generated_by": command or f"odvs-agent experiment --size {size.name}",
        "size": size.name, "seconds": round(seconds, 1), "workers": workers,
        "timing": {k: round(v, 1) for k, v in timing.items()},
        "test_heading": heading, "curve_spread": "sample_sd", "significance": SIGNIFICANCE,
        "source_policy": {"policy_id": src_rec.policy_id, "seed": src["seed"], "success": src["success"],
                          "validation_2000": src["validation_2000"], "episodes": src["episodes"],
                          "test_heading": heading},
        "rows": rows, "parameter_study": study, "curves": curves, "paths": paths,
        "scenarios": {k: v["about"] for k, v in SCENARIOS.items()},
    }
    if heading_rows is not None:
        results["heading"] = heading_rows
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, sort_keys=True))
    out = render(results, out_dir)
    out["files"].insert(0, str(out_dir / "results.json"))
    out["files"].insert(2, str(out_dir / "first_agent_best.npz"))
    return out


def render(results: dict, out_dir: Path) -> dict:
    """results.md and the figures from a results dict (as loaded from results.json)."""
    from .figures import make_figures
    table = results_table(results)
    (out_dir / "results.md").write_text(results_markdown(results, table))
    files = [str(out_dir / "results.md")] + [str(p) for p in make_figures(results, out_dir)]
    return {"table": table, "files": files, "seconds": results.get("seconds"), "rows": results["rows"]}


# --- reporting -------------------------------------------------------------------------------------
def _pct(x, sd=None):
    if x is None:
        return "-"
    return f"{100 * x:.1f}" + (f" ± {100 * sd:.1f}" if sd is not None else "")


def _num(x):
    return "-" if x is None else f"{x:,.0f}"


def _ci(mean, ci, pct=True):
    """"mean [low, high]" in percent (or in episodes with pct=False); the mean alone without an interval."""
    if mean is None:
        return "-"
    f = (lambda x: f"{100 * x:.1f}") if pct else _num
    return f(mean) + (f" [{f(ci[0])}, {f(ci[1])}]" if ci else "")


def _sd(sd, pct=True):
    if sd is None:
        return "-"
    return f"{100 * sd:.1f}" if pct else _num(sd)


def _p(p):
    """"= 0.027" or "< 0.001"."""
    return f"= {p:.2g}" if p >= 0.001 else "< 0.001"


def _row_success(r: dict) -> tuple[str, str, str]:
    """(mean [95% CI], sample SD, the other heading measure's mean [95% CI]) of a row's 2000-test success."""
    if "success_sd" not in r:  # an older results file: mean +- population SD, image heading
        return _pct(r["success_mean"], r.get("success_std")), "-", "-"
    other = next(h for h in K.HEADING_MEASURES if h != r.get("test_heading", "image"))
    return (_ci(r["success_mean"], r["success_ci95"]), _sd(r["success_sd"]),
            _ci(r.get(f"success_{other}_mean"), r.get(f"success_{other}_ci95")))


def _row_episodes(r: dict) -> tuple[str, str]:
    if "episodes_sd" not in r:
        return f"{_num(r['episodes_mean'])} ± {_num(r.get('episodes_std'))}", "-"
    return _ci(r["episodes_mean"], r["episodes_ci95"], pct=False), _sd(r["episodes_sd"], pct=False)


def _measures(results: dict) -> tuple[str, str]:
    """(the test heading of the results' figures, the other measure); files without the field are older
    ones, scored with image-uniform headings."""
    main = results.get("test_heading", "image")
    return main, next(h for h in K.HEADING_MEASURES if h != main)


def results_table(results: dict) -> str:
    main, other = _measures(results)
    head = ("| experiment | scenario | preset | start | seeds | episodes, mean [95% CI] | episodes, sample SD | "
            f"success % (2000 tests, {main} heading), mean [95% CI] | success %, sample SD | "
            f"success % (same starts, {other} heading), mean [95% CI] | "
            "success % (200) | jumpstart % | ep. to 90% | ep. to 95% | ep. to zero's final (share) | paper |")
    lines = [head, "|" + "---|" * 16]
    for r in results["rows"]:
        start = "zero" if r["start"] == "zero" else "copy"
        share = "-"
        if r.get("episodes_to_zero_final") is not None:
            share = f"{_num(r['episodes_to_zero_final'])} ({100 * r.get('fraction_of_zero_episodes', 0):.1f}%)"
        elif r["experiment"] == "transfer":
            share = "not reached"
        paper = r.get("paper")
        ep_ci, ep_sd = _row_episodes(r)
        s_ci, s_sd, s_image = _row_success(r)
        lines.append(
            f"| {r['experiment']} | {r['scenario']} | {r['preset']} | {start} | {r['seeds']} | "
            f"{ep_ci} | {ep_sd} | {s_ci} | {s_sd} | {s_image} | "
            f"{_pct(r['success_200_mean'])} | {_pct(r.get('jumpstart_success'))} | "
            f"{_num(r['episodes_to_90'])} ({r['reached_90']}/{r['seeds']}) | "
            f"{_num(r['episodes_to_95'])} ({r['reached_95']}/{r['seeds']}) | {share} | "
            + (f"{paper['episodes']} ep., {paper['success_200']}" if paper else "") + " |")
    return "\n".join(lines)


def _find(rows, experiment, scenario, preset_name):
    return next((r for r in rows if r["experiment"] == experiment and r["scenario"] == scenario
                 and r["preset"] == preset_name), None)


def targets(results: dict) -> list[tuple[str, str, bool | None]]:
    """The issue's targets, each with what was measured and whether it is met (None: not measured)."""
    rows = results["rows"]
    out: list[tuple[str, str, bool | None]] = []
    main, other = _measures(results)
    first = _find(rows, "first-agent", "first", "paper")
    if first:
        beside = (f"; {other} heading {_pct(first[f'success_{other}_mean'])}%"
                  if first.get(f"success_{other}_mean") is not None else "")
        out.append((f"paper preset: mean greedy success >= 95% at 1.8 m (2000 tests, {main} heading)",
                    f"{_pct(first['success_mean'])}% ({first['seeds']} seeds{beside}; on the first 200 tests "
                    f"{_pct(first['success_200_mean'])}%), {_num(first['episodes_mean'])} episodes",
                    first["success_mean"] >= 0.95))
    for sc, h in (("T1", "2.0"), ("T2", "2.4")):
        r = _find(rows, "transfer", sc, "paper-relearn")
        if r:
            out.append((f"paper preset: >= 95% at {h} m after the copy ({sc})",
                        f"{_pct(r['success_mean'])}% after re-learning, jumpstart {_pct(r['jumpstart_success'])}%",
                        r["success_mean"] >= 0.95))
    tuned = _find(rows, "first-agent", "first", "tuned")
    if tuned:
        out.append(("tuned preset: mean greedy success >= 98% at 1.8 m in <= 16,400 episodes",
                    f"{_pct(tuned['success_mean'])}% in {_num(tuned['episodes_mean'])} episodes ({tuned['seeds']} seeds)",
                    tuned["success_mean"] >= 0.98 and tuned["episodes_mean"] <= 16400))
    tr = [r for r in rows if r["experiment"] == "transfer"]
    if tr:
        ok = sum(r["ends_at_or_above_jumpstart"] for r in tr)
        n = sum(r["seeds"] for r in tr)
        out.append(("every scenario: re-learning ends no lower than the jumpstart",
                    f"{ok} of {n} re-learning runs end at or above their jumpstart (2000 tests)", ok == n))
    for sc in ("T3", "T4", "T5"):
        for r in (x for x in tr if x["scenario"] == sc):
            frac = r.get("fraction_of_zero_episodes")
            out.append((f"{sc} ({r['preset']}): copy + re-learning reaches zero's success in <= 1/5 of zero's episodes",
                        "not reached" if frac is None else
                        f"{_num(r['episodes_to_zero_final'])} episodes = {100 * frac:.1f}% of zero's "
                        f"{_num(r.get('zero_episodes_mean'))}", frac is not None and frac <= 0.2))
    z6 = _find(rows, "control-from-zero", "T6", "paper")
    for r in (x for x in tr if x["scenario"] == "T6"):
        if z6 is None:
            continue
        mine, zero = r["episodes_to_95"], z6["episodes_to_95"]
        mode = "adoption on" if preset(r["preset"]).adopt.enabled else "adoption off, as in the paper"
        out.append((f"T6 ({r['preset']}, {mode}): notices the copy does not fit and reaches 95% in no more "
                    "episodes than from zero",
                    f"adopted {r.get('adopted')}, jumpstart {_pct(r['jumpstart_success'])}%; 95% after "
                    f"{_num(mine)} episodes ({r['reached_95']}/{r['seeds']} seeds) vs from zero {_num(zero)} "
                    f"({z6['reached_95']}/{z6['seeds']} seeds)",
                    None if mine is None else (zero is None or mine <= zero) and r["reached_95"] >= z6["reached_95"]))
    return out


def results_markdown(results: dict, table: str) -> str:
    src = results["source_policy"]
    main, other = _measures(results)
    heading_text = {
        "floor": "their headings uniform on the floor (the robot's orientation in the world, as a person would "
                 "place it; SPEC section 3)",
        "image": "their headings uniform in the image"}
    lines = [
        f"# Results ({results['size']} size)", "",
        f"Generated by `{results['generated_by']}` in {results['seconds']:.0f} s with {results['workers']} workers "
        f"(parameter study {results['timing']['parameter_study_s']:.0f} s for "
        f"{results['timing']['parameter_study_trainings']:.0f} trainings, first agent "
        f"{results['timing']['first_agent_s']:.0f} s, transfer {results['timing']['transfer_s']:.0f} s).",
        "Success is greedy, learning off, on the same 2000 test starts for every policy (and on their first 200,",
        f"the paper's own test count), {heading_text[main]}.",
    ]
    if "success_sd" in (results["rows"][0] if results["rows"] else {}):
        lines += [
            f"Beside it, the same starts with the heading uniform in the {other} instead (the older figures' "
            "measure; same positions and targets).",
            "Over seeds: the mean with its 95% confidence interval (Student t, `scipy.stats.t`) in brackets, and",
            "the sample standard deviation (ddof = 1) in its own column; a lone seed has neither."]
    else:
        lines += ["Over seeds: mean ± standard deviation."]
    lines += [
        "Episodes to 90% / 95% are read from validation checkpoints (a separate",
        "stream), averaged over the seeds that reached the level (count in brackets). The transferred policy is",
        f"the paper preset's best run on the validation stream: seed {src['seed']}, {_pct(src['success'])}% on the",
        f"test starts, `{src['policy_id'][:23]}...`.", "",
        "\"ep. to zero's final (share)\": the episodes (probes included) after which re-learning from the",
        "copy first reaches the final validation success of learning from zero on the same camera, and",
        "that number as a share of the episodes learning from zero took in all.", "",
        table, "",
        "Scenarios: " + "; ".join(f"{k}: {v}" for k, v in results["scenarios"].items()), "",
        "## The targets: the paper's figures and the project's goals", "",
        "| target | measured | met |", "|---|---|---|",
    ]
    for name, measured, ok in targets(results):
        lines.append(f"| {name} | {measured} | {'-' if ok is None else 'yes' if ok else '**no**'} |")
    lines.append("")
    if results.get("heading"):
        h = results["heading"]
        lines += ["## Test heading: uniform on the floor against uniform in the image", ""]
        alone = f"python -m bench.heading_measures --seeds {h['seeds']}" if h["seeds"] >= 2 else results["generated_by"]
        lines += heading_markdown(h, alone)
        lines += ["", f"(The same figures come out of `{results['generated_by']}`: the first agent's seeds, "
                      "then more of the same preset.)", ""]
    st = results["parameter_study"]
    for key, title, cols in (("delta_t", "Delta_t (alpha 0.5, gamma 0.95, lambda 0.02)", ("delta_t",)),
                             ("alpha_lambda", "alpha and lambda (gamma 0.95, Delta_t 14)", ("alpha", "lam")),
                             ("alpha_gamma", "alpha and gamma (lambda 0.1, Delta_t 14)", ("alpha", "gamma"))):
        if not st.get(key):
            continue
        lines += [f"## Parameter study: {title}", "",
                  "| " + " | ".join(cols) + " | seeds | episodes, mean [95% CI] | episodes, sample SD | "
                  f"success % (2000, {main} heading), mean [95% CI] | success %, sample SD | "
                  f"success % ({other} heading) | success % (200) |",
                  "|" + "---|" * (len(cols) + 7)]
        for e in st[key]:
            ep_ci, ep_sd = _row_episodes(e)
            s_ci, s_sd, s_other = _row_success(e)
            lines.append("| " + " | ".join(f"{e[c]:g}" for c in cols) +
                         f" | {e['seeds']} | {ep_ci} | {ep_sd} | {s_ci} | {s_sd} | "
                         f"{_pct(e.get(f'success_{other}_mean'))} | {_pct(e['success_200_mean'])} |")
        lines.append("")
    return "\n".join(lines)
