"""Offline training and experiments in a Rerun recording, beside the PNG figures.

Everything here is logged *after* a run, from its results (never from inside the compiled learning
loop), through ``viewer.recording.Viewer``; every function returns at once when the viewer is off.

Usage::

    odvs-agent train --max-episodes 20000 --curve-every 1000 --rerun save:out/train/run.rrd
    odvs-agent transfer first.npz --scenario T1 --rerun save:out/t1/run.rrd
    odvs-agent experiment --size demo --out out/exp --rerun save:out/exp/run.rrd
    odvs-agent experiment --out out/exp --render-only --rerun save:out/exp/run.rrd   # from results.json
    rerun out/exp/run.rrd

``--rerun MODE`` takes the modes of ``viewer.recording`` (off, save:PATH, connect[:URL], serve[:PORT]);
``--rerun-id ID`` is the recording id (default ``odvs``), ``--rerun-run NAME`` the run's name under
``/train`` (train and transfer; default ``<preset>-seed<seed>[-<scenario>]``). The ``paper`` preset
records no learning curve by itself: ``--curve-every N`` adds validation checkpoints (they do not change
what is learned unless the preset keeps the best checkpoint, as ``tuned`` and ``*-relearn`` do).

Entity layout (all under ``/train``, timeline ``episode`` = learning episodes; ids are made of
``[A-Za-z0-9_-]``, anything else becomes ``_``):

    /train/<run>/success_rate             Scalars: validation success at each checkpoint (0..1)
    /train/<run>/success_rate_std         Scalars: its std over seeds (experiments' mean curves)
    /train/<run>/missions                 Scalars: LEM missions so far, at the episode each ended
    /train/<run>/mission_episodes         Scalars: episodes that mission took
    /train/<run>/test_success_rate        Scalars: greedy success on the test episodes, at the end
    /train/<run>/events                   TextLog: a summary of the run (and the kept checkpoint)
    /train/<exp>/<scenario>/<preset>/...  the same per experiment row (``<exp>`` = first-agent,
                                          transfer, control-from-zero), from ``results["curves"]``
    /train/<row>/<group>/ring             LineStrips2D (static): the mirror's rim and zone circles
    /train/<row>/<group>/<i>              LineStrips2D (static): sample path i in image pixels
    /train/<row>/<group>/<i>/poses        Points2D (static): its poses, coloured by speed level
    /train/<row>/<group>/<i>/heading      Arrows2D (static): the robot's heading at each pose
    /train/<row>/<group>/<i>/target       Points2D + label (static): its target

where ``<group>`` is ``paths`` (first agent, ``<row>`` = first-agent/first/paper) or
``paths/before`` and ``paths/after`` (``<row>`` = transfer/T1/paper-relearn, ...). A 2D view with
its origin at a group shows it like the PNG's path figure (image coordinates, v down). Experiments send
their own layout (``experiments_blueprint``: a tab of curves per experiment, a 2D view per path
group, so groups never overlap); a training run sends ``training_blueprint``.
"""
from __future__ import annotations

import math
import re
from typing import Any, Callable, Iterable, Sequence

from viewer import recording as rv

SPEED_RGB = ((44, 123, 182), (242, 142, 43), (214, 39, 40))  # slow, medium, fast (as agent.figures)
FINAL_RGB = (0, 0, 0)
HEADING_PX = 9.0
CIRCLE_POINTS = 129

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]")


def safe_id(*parts: str) -> str:
    """An entity path made of safe parts: each "/"-separated piece with characters outside
    ``[A-Za-z0-9_-]`` replaced by ``_`` (empty pieces dropped)."""
    out = []
    for p in parts:
        for piece in str(p).split("/"):
            if piece:
                out.append(_UNSAFE.sub("_", piece))
    return "/".join(out) or "_"


# --- mission progress (collected in Python while training, logged after) ---------------------------
class MissionLog:
    """An ``on_mission`` callback for ``agent.train.train``: keeps (missions done, episodes) and passes
    the call on to ``then`` (a progress bar). Called once per mission, never per learning step."""

    def __init__(self, then: Callable[[int, int, int], None] | None = None) -> None:
        self.then = then
        self.points: list[tuple[int, int]] = []
        self.total = 0

    def __call__(self, done: int, total: int, episodes: int) -> None:
        self.points.append((int(done), int(episodes)))
        self.total = int(total)
        if self.then is not None:
            self.then(done, total, episodes)


# --- helpers ------------------------------------------------------------------------------------------
def _num(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def curve_points(result: Any) -> list[tuple[int, float, float | None]]:
    """(episode, success, std or None) of a run's curve, by episode: from a ``TrainResult`` (its
    ``curve`` of checkpoints), a dict with a ``curve`` ([episode, success(, std)] rows, as
    ``TrainResult.to_dict`` and the experiments write) or such a list itself."""
    data = result
    if isinstance(result, dict):
        data = result.get("curve")
    elif hasattr(result, "curve"):
        data = result.curve
    out = []
    for p in data or []:
        if hasattr(p, "episode"):
            ep, s, sd = p.episode, p.success, None
        elif isinstance(p, (list, tuple)) and len(p) >= 2:
            ep, s, sd = p[0], p[1], (p[2] if len(p) >= 3 else None)
        else:
            continue
        ep, s = _num(ep), _num(s)
        if math.isfinite(ep) and math.isfinite(s):
            sd = _num(sd) if sd is not None else None
            out.append((int(ep), s, sd if sd is not None and math.isfinite(sd) else None))
    out.sort(key=lambda t: t[0])
    return out


def _get(result: Any, name: str, default=None):
    if isinstance(result, dict):
        return result.get(name, default)
    return getattr(result, name, default)


def _circle(cx: float, cy: float, r: float) -> list[list[float]]:
    return [[cx + r * math.cos(2 * math.pi * k / (CIRCLE_POINTS - 1)),
             cy + r * math.sin(2 * math.pi * k / (CIRCLE_POINTS - 1))] for k in range(CIRCLE_POINTS)]


def _speed_rgb(a: float, n_omega: int) -> tuple[int, int, int]:
    if math.isfinite(a) and a >= 0:
        return SPEED_RGB[min(int(a) // n_omega, len(SPEED_RGB) - 1)]
    return FINAL_RGB


# --- one training run -----------------------------------------------------------------------------------
def log_training(viewer: rv.Viewer, run: str, result: Any, *, missions: Sequence[tuple[int, int]] | None = None,
                 evaluation: Any = None, label: str | None = None, summary: str | None = None) -> dict[str, int]:
    """Log one run's series at ``/train/<run>/...`` on the ``episode`` timeline.

    result: a ``TrainResult`` or a dict with ``curve`` (and optionally ``episodes``, ``best_episode``);
    missions: (missions done, episodes) pairs (``MissionLog.points``); evaluation: an ``EvalResult``
    or a success rate, logged as one ``test_success_rate`` point at the last episode; label: the
    legend prefix (default: run); summary: a line for ``events`` (default: built from the result).
    Returns the number of points logged per series (empty when the viewer is off)."""
    if not viewer.enabled:
        return {}
    run = safe_id(run)
    label = label or run
    counts: dict[str, int] = {}
    curve = curve_points(result)
    p = {k: rv.train(run, k) for k in ("success_rate", "success_rate_std", "missions", "mission_episodes",
                                        "test_success_rate", "events")}
    names = {}
    if curve:
        names[p["success_rate"]] = f"{label}: success (validation)"
        if any(sd is not None for _, _, sd in curve):
            names[p["success_rate_std"]] = f"{label}: success std over seeds"
    if missions:
        names[p["missions"]] = f"{label}: LEM missions"
        names[p["mission_episodes"]] = f"{label}: episodes per mission"
    episodes = _get(result, "episodes")
    last = int(episodes) if isinstance(episodes, (int, float)) and math.isfinite(episodes) else \
        (curve[-1][0] if curve else (missions[-1][1] if missions else 0))
    test = None
    if evaluation is not None:
        test = _num(getattr(evaluation, "success_rate", evaluation))
        if math.isfinite(test):
            names[p["test_success_rate"]] = f"{label}: success (test, greedy)"
        else:
            test = None
    viewer.series_names(names)
    for ep, s, sd in curve:
        viewer.step(rv.EPISODE_TIMELINE, ep)
        viewer.scalar(p["success_rate"], s)
        counts["success_rate"] = counts.get("success_rate", 0) + 1
        if sd is not None:
            viewer.scalar(p["success_rate_std"], sd)
            counts["success_rate_std"] = counts.get("success_rate_std", 0) + 1
    prev = 0
    for done, ep in missions or ():
        viewer.step(rv.EPISODE_TIMELINE, ep)
        viewer.scalar(p["missions"], done)
        viewer.scalar(p["mission_episodes"], ep - prev)
        prev = ep
    if missions:
        counts["missions"] = counts["mission_episodes"] = len(missions)
    viewer.step(rv.EPISODE_TIMELINE, last)
    if test is not None:
        viewer.scalar(p["test_success_rate"], test)
        counts["test_success_rate"] = 1
    if summary is None:
        bits = [f"{label}: {last} episodes"]
        if curve:
            bits.append(f"final validation success {curve[-1][1]:.1%}")
        if test is not None:
            bits.append(f"test success {test:.1%}")
        best = _get(result, "best_episode")
        if best is not None:
            bits.append(f"kept the table of episode {best}")
        summary = ", ".join(bits)
    if summary:
        viewer.text(p["events"], summary)
        counts["events"] = 1
    return counts


# --- experiments ------------------------------------------------------------------------------------------
def curve_row(key: str) -> tuple[str, str, str]:
    """(experiment, scenario, preset) of a ``results["curves"]`` key, as ``run_experiments`` names them:
    ``first/<preset>`` -> first-agent; ``<scenario>/zero`` -> control-from-zero (preset paper);
    ``<scenario>/<preset>`` -> transfer."""
    head, _, tail = key.partition("/")
    if head == "first":
        return "first-agent", "first", tail or "paper"
    if tail == "zero":
        return "control-from-zero", head, "paper"
    return "transfer", head, tail or "_"


def path_home(key: str) -> tuple[str, str]:
    """(row id, group) of a ``results["paths"]`` key: ``first`` -> (first-agent/first/paper, paths);
    ``<scenario>/<before|after>`` -> (transfer/<scenario>/paper-relearn, paths/<before|after>)."""
    head, _, tail = key.partition("/")
    if head == "first" and not tail:
        return "first-agent/first/paper", "paths"
    if tail in ("before", "after"):
        return safe_id("transfer", head, "paper-relearn"), f"paths/{tail}"
    return safe_id("paths", key), "paths"


def _row_summary(row: dict) -> str:
    def pct(x):
        return "-" if x is None else f"{100 * x:.1f}%"

    def num(x):
        return "-" if x is None else f"{x:,.0f}"

    bits = [f"{row.get('experiment')} {row.get('scenario')} {row.get('preset')}: {row.get('seeds')} seeds",
            f"{num(row.get('episodes_mean'))} episodes", f"success {pct(row.get('success_mean'))} (2000 tests), "
            f"{pct(row.get('success_200_mean'))} (200)"]
    if row.get("jumpstart_success") is not None:
        bits.append(f"jumpstart {pct(row['jumpstart_success'])}")
    return ", ".join(bits)


def log_ring(viewer: rv.Viewer, path: str, zone_edges_px: Iterable[float], cx: float = 320.0,
             cy: float = 240.0) -> None:
    """The mirror's rim (the last zone edge) and the zone circles (the others), static."""
    if not viewer.enabled:
        return
    edges = sorted(float(e) for e in zone_edges_px)
    if not edges:
        return
    strips = [_circle(cx, cy, r) for r in edges]
    colours = [rv.COLOURS["zone"]] * (len(edges) - 1) + [rv.COLOURS["ring"]]
    viewer.strips(path, strips, colours=colours, static=True)


def log_paths(viewer: rv.Viewer, group: str, paths: Sequence[dict], zone_edges_px: Iterable[float],
              cx: float = 320.0, cy: float = 240.0, n_omega: int = 5) -> list[int]:
    """Sample paths (rows ``[u, v, heading_rad, action]``, image pixels) at ``group/<i>`` with their
    target, poses and headings, and the ring at ``group/ring``; all static. Returns the points per path."""
    if not viewer.enabled:
        return []
    log_ring(viewer, f"{group}/ring", zone_edges_px, cx, cy)
    counts = []
    for i, p in enumerate(x for x in paths if isinstance(x, dict)):
        rows = [r for r in (p.get("path") or []) if isinstance(r, (list, tuple)) and len(r) >= 2
                and math.isfinite(_num(r[0])) and math.isfinite(_num(r[1]))]
        uv = [[_num(r[0]), _num(r[1])] for r in rows]
        base = f"{group}/{i}"
        outcome = p.get("outcome", "?")
        steps = p.get("steps", max(0, len(rows) - 1))
        if uv:
            viewer.strips(base, [uv], colours=[rv.COLOURS["path"]],
                          labels=[f"path {i + 1}: {outcome}, {steps} steps"], static=True)
            act = [_num(r[3]) if len(r) >= 4 else float("nan") for r in rows]
            viewer.points(f"{base}/poses", uv, radii=[2.0] * len(uv),
                          colours=[_speed_rgb(a, n_omega) for a in act], static=True)
            hd = [(xy, _num(r[2])) for xy, r in zip(uv, rows) if len(r) >= 3 and math.isfinite(_num(r[2]))]
            if hd:
                viewer.arrows(f"{base}/heading", [xy for xy, _ in hd],
                              [[HEADING_PX * math.cos(h), HEADING_PX * math.sin(h)] for _, h in hd], static=True)
        tgt = p.get("target")
        if isinstance(tgt, (list, tuple)) and len(tgt) >= 2:
            viewer.points(f"{base}/target", [[_num(tgt[0]), _num(tgt[1])]], radii=[4.0],
                          colours=[rv.COLOURS["target"]], labels=[f"target {i + 1}"], static=True)
        counts.append(len(uv))
    return counts


def log_experiments(viewer: rv.Viewer, results: dict, cfg=None) -> dict[str, Any]:
    """Log an experiments results dict (``run_experiments``'s results.json): every mean curve of
    ``results["curves"]`` as the series of its row (``/train/<experiment>/<scenario>/<preset>/...``,
    with the row's numbers as an ``events`` line) and the sample paths of ``results["paths"]``.
    cfg (a LearningConfig) gives the ring's zone edges and centre (default: the paper preset's).
    Returns {"curves": {row id: points}, "paths": {group path: [points per path]}} (empty when off)."""
    if not viewer.enabled:
        return {}
    if cfg is None:
        from .config import preset
        cfg = preset("paper")
    results = results if isinstance(results, dict) else {}
    rows = {(r.get("experiment"), r.get("scenario"), r.get("preset")): r
            for r in results.get("rows") or [] if isinstance(r, dict)}
    out: dict[str, Any] = {"curves": {}, "paths": {}}
    for key, data in sorted((results.get("curves") or {}).items()):
        if not isinstance(key, str):
            continue
        exp, sc, pr = curve_row(key)
        run = safe_id(exp, sc, pr)
        row = rows.get((exp, sc, pr))
        curve = curve_points(data)
        if not curve:
            continue
        log_training(viewer, run, {"curve": curve, "episodes": curve[-1][0]}, label=f"{sc} {pr} ({exp})",
                     summary=_row_summary(row) if row else "")
        out["curves"][run] = len(curve)
    edges = cfg.state.zone_edges_px
    cx, cy = float(cfg.camera.cx), float(cfg.camera.cy)
    n_omega = len(cfg.actions.w_deg_s)
    for key, paths in sorted((results.get("paths") or {}).items()):
        if not isinstance(key, str):
            continue
        paths = [paths] if isinstance(paths, dict) else list(paths or [])
        row, group = path_home(key)
        where = rv.train(row, group)
        out["paths"][where] = log_paths(viewer, where, paths, edges, cx, cy, n_omega)
    viewer.send_blueprint(experiments_blueprint(sorted(out["curves"]), sorted(out["paths"])))
    return out


def experiments_blueprint(runs: Sequence[str], path_groups: Sequence[str]):
    """The experiments' layout: one tab of learning curves per experiment (first-agent, transfer,
    control-from-zero), one tab with a 2D view per group of sample paths (so that groups never
    overlap, as they would in Rerun's automatic layout), and the rows' summaries."""
    import rerun.blueprint as rrb

    experiments = sorted({r.split("/", 1)[0] for r in runs})
    curves = [rrb.TimeSeriesView(origin=rv.train(e, ""), name=f"{e} curves", axis_x=rv.whole_time_axis(),
                                 contents=[rv.train(r, "success_rate") for r in runs if r.split("/", 1)[0] == e])
              for e in experiments]
    paths = [rrb.Spatial2DView(origin=g, name=g.removeprefix("/train/"),
                               visual_bounds=rrb.VisualBounds2D(x_range=[0, 640], y_range=[0, 480]))
             for g in path_groups]
    tabs = [*curves]
    if paths:
        tabs.append(rrb.Grid(*paths, name="sample paths"))
    tabs.append(rrb.TextLogView(origin="/train", name="rows"))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(state="expanded"))


def training_blueprint(run: str):
    """One training run's layout: its curves and its summary."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Vertical(rrb.TimeSeriesView(origin=rv.train(run, ""), name=f"{run} curves",
                                                         axis_x=rv.whole_time_axis()),
                                      rrb.TextLogView(origin=rv.train(run, ""), name="summary"), row_shares=[4, 1]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))


def report(viewer: rv.Viewer) -> str:
    """One line saying where the recording went (for the commands' output)."""
    lines = []
    for kind, arg in rv.parse_mode(viewer.mode):
        if kind == "save":
            lines.append(f"saved {arg} (open with: rerun {arg})")
        elif kind == "connect":
            lines.append(f"sent to {arg}")
        else:
            urls = ", ".join(f"{k} {u}" for k, u in viewer.urls.items()) or f"port {arg}"
            lines.append(f"served at {urls} (the hub stops when this command ends)")
    return "rerun: " + "; ".join(lines) if lines else "rerun: off"


__all__ = ["MissionLog", "curve_points", "curve_row", "experiments_blueprint", "log_experiments", "log_paths",
           "log_ring", "log_training", "path_home", "report", "safe_id", "training_blueprint"]
