"""PNG figures of the experiment results (the paper's Figs. 5-15 and our learning curves).

``make_figures(results, out_dir)`` reads the results dict (as loaded from ``results.json``) and
writes one PNG per figure whose data is present; a figure whose data is absent is skipped, so the
demo-size experiment (which has only part of the data) still gets the figures it can have.

Figures (fixed file names):

- ``fig05_06_delta_t.png``           episodes and greedy success vs Delta_t (paper Figs. 5-6)
- ``fig07_08_alpha_lambda.png``      episodes and success vs alpha, one line per lambda, gamma = 0.95
- ``fig09_10_alpha_gamma.png``       episodes and success vs alpha, one line per gamma, lambda = 0.1
- ``fig_learning_curves.png``        validation success vs learning episodes, first agent and T1..T6
- ``fig11_13_paths.png``             sample greedy paths after first learning (paper Figs. 11-13)
- ``fig14_15_relearning_paths.png``  the same start before / after re-learning, per scenario

Success values may be fractions (0..1) or percentages; fractions are shown as percent.
Paths are in image coordinates (u right, v down, px); a path row is ``[u, v, heading_rad, action]``
with the heading in the image (atan2 convention, 0 along +u, +pi/2 along +v) and action -1 on the
final pose; the speed level of action a is a // 5 (0 slow, 1 medium, 2 fast).

Only matplotlib's Agg backend is used; no window is ever opened.
"""
from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import Any, Iterable

import matplotlib

matplotlib.use("Agg")
import matplotlib.colors  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch  # noqa: E402

import numpy as np  # noqa: E402

DPI = 110

# Image geometry (SPEC section 1-2): 640x480 image, ring r <= 240 px around (320, 240), blind
# disc r <= 10 px (the tripod), zone edges, 4 px goal radius.
CX, CY = 320.0, 240.0
RING_PX = 240.0
BLIND_PX = 10.0
ZONE_EDGES_PX = (40.0, 100.0, 160.0, 210.0)
GOAL_PX = 4.0
N_OMEGA = 5  # actions per speed level: a = 5 * i_v + i_w

PAPER_DELTA_T = 14
PAPER_FIRST_EPISODES = 16_400  # mean over runs, first agent (SPEC section 5)
PAPER_FIRST_SUCCESS = 95.0  # percent, 200 tests

SPEED_COLOURS = ("#2c7bb6", "#f28e2b", "#d62728")  # slow, medium, fast
SPEED_NAMES = ("slow (0.08 m/s)", "medium (0.20 m/s)", "fast (0.50 m/s)")

SCENARIO_TITLES = {
    "T1": "T1: camera at 2.0 m",
    "T2": "T2: camera at 2.4 m",
    "T3": "T3: another mirror",
    "T4": "T4: another robot",
    "T5": "T5: mirror + robot + noise",
    "T6": "T6: mirrored camera",
}

FILES = (
    "fig05_06_delta_t.png",
    "fig07_08_alpha_lambda.png",
    "fig09_10_alpha_gamma.png",
    "fig_learning_curves.png",
    "fig11_13_paths.png",
    "fig14_15_relearning_paths.png",
)


# --------------------------------------------------------------------------------------------
# small helpers


def _natural_key(s: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _num(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _pct_factor(values: Iterable[float]) -> float:
    """100 if the success values look like fractions (all within [0, 1]), else 1."""
    vals = [v for v in values if v is not None and np.isfinite(v)]
    if vals and max(vals) <= 1.0 + 1e-9:
        return 100.0
    return 1.0


def _rows(results: dict, key: str) -> list[dict]:
    ps = results.get("parameter_study") or {}
    rows = ps.get(key) or []
    return [r for r in rows if isinstance(r, dict)]


def _stat(rows: list[dict], name: str) -> np.ndarray:
    return np.array([_num(r.get(name)) for r in rows], dtype=float)


def _has(rows: list[dict], name: str) -> bool:
    return any(np.isfinite(_num(r.get(name))) for r in rows)


def _save(fig, path: Path, written: list[Path]) -> None:
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    written.append(path)


def _thousands(ax, axis: str = "y") -> None:
    fmt = matplotlib.ticker.FuncFormatter(lambda x, _pos: f"{x:,.0f}")
    (ax.yaxis if axis == "y" else ax.xaxis).set_major_formatter(fmt)


# --------------------------------------------------------------------------------------------
# parameter study


def _spread(rows: list[dict], base: str) -> tuple[np.ndarray, str]:
    """Error-bar half widths of ``base`` (e.g. "success") and what they are: the 95% confidence
    interval of the mean (``base_ci95`` = [low, high]) when the rows have it, else the sample SD
    (``base_sd``), else the SD of older results files (``base_std``)."""
    if any(isinstance(r.get(f"{base}_ci95"), (list, tuple)) for r in rows):
        half = [(_num(r[f"{base}_ci95"][1]) - _num(r[f"{base}_ci95"][0])) / 2
                if isinstance(r.get(f"{base}_ci95"), (list, tuple)) and len(r[f"{base}_ci95"]) == 2 else float("nan")
                for r in rows]
        return np.array(half, dtype=float), "mean, 95% CI over seeds"
    if _has(rows, f"{base}_sd"):
        return _stat(rows, f"{base}_sd"), "mean ± sample SD over seeds"
    return _stat(rows, f"{base}_std"), "mean ± std over seeds"


def _errorbar(ax, x, mean, std, scale=1.0, **kw):
    mean = np.asarray(mean, float) * scale
    std = np.asarray(std, float) * scale
    yerr = np.where(np.isfinite(std), std, 0.0)
    ok = np.isfinite(mean)
    if not ok.any():
        return None
    return ax.errorbar(np.asarray(x, float)[ok], mean[ok], yerr=yerr[ok], capsize=3,
                       marker="o", markersize=4, linewidth=1.4, **kw)


def _fig_delta_t(results: dict, out: Path, written: list[Path]) -> None:
    rows = [r for r in _rows(results, "delta_t") if np.isfinite(_num(r.get("delta_t")))]
    if not rows:
        return
    rows.sort(key=lambda r: _num(r["delta_t"]))
    x = _stat(rows, "delta_t")
    fig, (ax_e, ax_s) = plt.subplots(1, 2, figsize=(11, 4.3))

    if _has(rows, "episodes_mean"):
        err, what = _spread(rows, "episodes")
        _errorbar(ax_e, x, _stat(rows, "episodes_mean"), err, color="tab:blue", label=f"this project ({what})")
    ax_e.plot([PAPER_DELTA_T], [PAPER_FIRST_EPISODES], marker="*", markersize=13, color="black",
              linestyle="none", label=f"paper: {PAPER_FIRST_EPISODES:,} episodes")
    ax_e.set_xlabel(r"LEM $\Delta t$ (episodes per mission)")
    ax_e.set_ylabel("learning episodes")
    ax_e.set_title(r"Learning episodes vs $\Delta t$ (paper Fig. 5)")
    _thousands(ax_e)

    f = _pct_factor(list(_stat(rows, "success_mean")) + list(_stat(rows, "success_200_mean")))
    if _has(rows, "success_200_mean"):
        _errorbar(ax_s, x + 0.12, _stat(rows, "success_200_mean"), _spread(rows, "success_200")[0], f,
                  color="tab:green", alpha=0.45, label="200 tests")
    if _has(rows, "success_mean"):
        err, what = _spread(rows, "success")
        _errorbar(ax_s, x, _stat(rows, "success_mean"), err, f, color="tab:green", label=f"2000 tests ({what})")
    ax_s.plot([PAPER_DELTA_T], [PAPER_FIRST_SUCCESS], marker="*", markersize=13, color="black",
              linestyle="none", label=f"paper: {PAPER_FIRST_SUCCESS:.0f}% (200 tests)")
    ax_s.set_xlabel(r"LEM $\Delta t$ (episodes per mission)")
    ax_s.set_ylabel("greedy success (%)")
    ax_s.set_title(r"Greedy success vs $\Delta t$ (paper Fig. 6)")

    for ax in (ax_e, ax_s):
        ax.axvline(PAPER_DELTA_T, color="grey", linestyle="--", linewidth=1,
                   label=rf"paper's choice $\Delta t$ = {PAPER_DELTA_T}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    a = rows[0]
    fig.suptitle(rf"First agent, parameter study: $\alpha$ = {_num(a.get('alpha')):g}, "
                 rf"$\gamma$ = {_num(a.get('gamma')):g}, $\lambda$ = {_num(a.get('lam')):g}"
                 + (f", {int(_num(a['seeds']))} seeds per point" if np.isfinite(_num(a.get('seeds'))) else ""),
                 fontsize=10)
    fig.tight_layout()
    _save(fig, out / FILES[0], written)


def _fig_vs_alpha(results: dict, out: Path, written: list[Path], *, key: str, fixed: str,
                  fixed_value: float, group: str, group_label: str, fig_nums: tuple[int, int],
                  file_name: str) -> None:
    rows = [r for r in _rows(results, key)
            if np.isfinite(_num(r.get("alpha"))) and np.isfinite(_num(r.get(group)))
            and math.isclose(_num(r.get(fixed, fixed_value)), fixed_value, rel_tol=1e-6, abs_tol=1e-9)]
    if not rows:
        return
    groups: dict[float, list[dict]] = {}
    for r in rows:
        groups.setdefault(_num(r[group]), []).append(r)
    keys = sorted(groups)
    alphas = sorted({_num(r["alpha"]) for r in rows})
    span = (alphas[-1] - alphas[0]) if len(alphas) > 1 else 1.0
    cmap = plt.get_cmap("viridis")
    colours = [cmap(0.85 * i / max(1, len(keys) - 1)) for i in range(len(keys))]
    f = _pct_factor(_stat(rows, "success_mean").tolist() + _stat(rows, "success_200_mean").tolist())
    s_name = "success_mean" if _has(rows, "success_mean") else "success_200_mean"
    s_base = "success" if s_name == "success_mean" else "success_200"

    fig, (ax_e, ax_s) = plt.subplots(1, 2, figsize=(11, 4.3))
    for i, g in enumerate(keys):
        grp = sorted(groups[g], key=lambda r: _num(r["alpha"]))
        x = _stat(grp, "alpha") + (i - (len(keys) - 1) / 2) * 0.008 * span  # dodge error bars
        lab = f"{group_label} = {g:g}"
        _errorbar(ax_e, x, _stat(grp, "episodes_mean"), _spread(grp, "episodes")[0], color=colours[i], label=lab)
        _errorbar(ax_s, x, _stat(grp, s_name), _spread(grp, s_base)[0], f, color=colours[i], label=lab)
    fixed_sym = {"gamma": r"$\gamma$", "lam": r"$\lambda$"}[fixed]
    ax_e.set_ylabel("learning episodes")
    ax_e.set_title(f"Learning episodes vs " + r"$\alpha$" + f" (paper Fig. {fig_nums[0]})")
    _thousands(ax_e)
    tests = "2000" if s_name == "success_mean" else "200"
    ax_s.set_ylabel(f"greedy success (%, {tests} tests)")
    ax_s.set_title(f"Greedy success vs " + r"$\alpha$" + f" (paper Fig. {fig_nums[1]})")
    for ax in (ax_e, ax_s):
        ax.set_xlabel(r"learning rate $\alpha$")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    seeds = _num(rows[0].get("seeds"))
    fig.suptitle(f"First agent at {fixed_sym} = {fixed_value:g}, {_spread(rows, s_base)[1]}"
                 + (f" ({int(seeds)} per point)" if np.isfinite(seeds) else ""), fontsize=10)
    fig.tight_layout()
    _save(fig, out / file_name, written)


# --------------------------------------------------------------------------------------------
# learning curves


def _curve(data) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    pts = [p for p in (data or []) if isinstance(p, (list, tuple)) and len(p) >= 2]
    if not pts:
        return None
    ep = np.array([_num(p[0]) for p in pts])
    m = np.array([_num(p[1]) for p in pts])
    s = np.array([_num(p[2]) if len(p) >= 3 else float("nan") for p in pts])
    order = np.argsort(ep, kind="stable")
    return ep[order], m[order], s[order]


_CURVE_STYLE = {
    "paper-relearn": dict(color="tab:blue", label="re-learning from the copy (paper)"),
    "short-relearn": dict(color="tab:orange", label="re-learning from the copy (short)"),
    "zero": dict(color="0.35", linestyle="--", label="from zero (control)"),
}


def _fig_curves(results: dict, out: Path, written: list[Path]) -> None:
    curves = {}
    for k, data in (results.get("curves") or {}).items():
        c = _curve(data) if isinstance(k, str) and "/" in k else None
        if c is not None:
            curves[k] = c
    if not curves:
        return
    first = sorted(k for k in curves if k.startswith("first/"))
    scen = sorted({k.split("/", 1)[0] for k in curves if not k.startswith("first/")}, key=_natural_key)
    panels = (["first"] if first else []) + scen
    n = len(panels)
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.1 * ncols, 3.5 * nrows + 0.5), squeeze=False,
                             sharey=True)
    f = _pct_factor(np.concatenate([c[1] for c in curves.values()]))
    other = iter(plt.get_cmap("tab10").colors[2:])
    extra_colour: dict[str, Any] = {}

    for idx, panel in enumerate(panels):
        ax = axes[idx // ncols][idx % ncols]
        if panel == "first":
            keys = first
            ax.set_title("First agent (1.8 m), from zero", fontsize=10)
        else:
            keys = sorted((k for k in curves if k.split("/", 1)[0] == panel), key=_natural_key)
            ax.set_title(SCENARIO_TITLES.get(panel, panel), fontsize=10)
        for k in keys:
            ep, m, s = curves[k]
            name = k.split("/", 1)[1]
            if panel == "first":
                style = dict(label=f"preset '{name}'")
                if name not in extra_colour:
                    extra_colour[name] = {"paper": "tab:blue", "tuned": "tab:green"}.get(name) or next(other, "k")
                style["color"] = extra_colour[name]
            else:
                style = dict(_CURVE_STYLE.get(name, {}))
                if not style:
                    if name not in extra_colour:
                        extra_colour[name] = next(other, "k")
                    style = dict(color=extra_colour[name], label=name)
            line, = ax.plot(ep, m * f, linewidth=1.5, marker="." if len(ep) < 40 else None, **style)
            ok = np.isfinite(s)
            if ok.any():
                ax.fill_between(ep[ok], (m[ok] - s[ok]) * f, np.minimum(m[ok] + s[ok], 1.0 if f == 100 else 100) * f,
                                color=line.get_color(), alpha=0.15, linewidth=0)
            if panel != "first" and name != "zero" and ep.size and ep[0] == 0:
                ax.plot([0], [m[0] * f], marker="D", color=line.get_color(), markersize=5)
        for lvl in (90, 95):
            ax.axhline(lvl, color="k", linestyle=":", linewidth=0.9)
            ax.text(1.0, lvl, f"{lvl}% ", transform=ax.get_yaxis_transform(), ha="right", va="bottom",
                    fontsize=7, color="0.3")
        ax.set_ylim(0, 101)
        ax.set_xlim(left=0)
        ax.grid(True, alpha=0.25)
        ax.set_xlabel("learning episodes")
        _thousands(ax, "x")
        if idx % ncols == 0:
            ax.set_ylabel("greedy success (%, validation)")
        ax.legend(fontsize=7, loc="lower right")
    for idx in range(n, nrows * ncols):
        axes[idx // ncols][idx % ncols].set_visible(False)
    sd = "sample SD" if results.get("curve_spread") == "sample_sd" else "std"
    fig.suptitle(f"Learning curves: mean ± {sd} over seeds; ◆ = jumpstart of the copied table (episode 0)",
                 fontsize=10)
    fig.tight_layout()
    _save(fig, out / FILES[3], written)


# --------------------------------------------------------------------------------------------
# paths in the image


def _path_array(p: dict) -> np.ndarray:
    rows = [r for r in (p.get("path") or []) if isinstance(r, (list, tuple)) and len(r) >= 2]
    arr = np.full((len(rows), 4), np.nan)
    for i, r in enumerate(rows):
        for j in range(min(4, len(r))):
            arr[i, j] = _num(r[j])
    return arr


def _draw_image_frame(ax, labels: bool = True) -> None:
    ax.set_facecolor("0.82")  # outside the mirror's view
    ax.add_patch(Circle((CX, CY), RING_PX, facecolor="white", edgecolor="0.15", linewidth=1.2, zorder=0))
    for r in ZONE_EDGES_PX:
        ax.add_patch(Circle((CX, CY), r, fill=False, edgecolor="0.6", linewidth=0.6, zorder=1))
    if labels:  # zone names along the upper-right diagonal
        edges = (BLIND_PX,) + ZONE_EDGES_PX + (RING_PX,)
        c, s = math.cos(math.radians(-40.0)), math.sin(math.radians(-40.0))
        for k in range(5):
            rm = 0.5 * (edges[k] + edges[k + 1])
            ax.text(CX + rm * c, CY + rm * s, f"Z{k + 1}", fontsize=6.5, color="0.5", ha="center",
                    va="center", zorder=1)
    ax.add_patch(Circle((CX, CY), BLIND_PX, facecolor="black", edgecolor="black", zorder=5))
    ax.set_aspect("equal")


def _speed_colours(act: np.ndarray) -> list:
    cols = []
    for a in act:
        if np.isfinite(a) and a >= 0:
            cols.append(SPEED_COLOURS[min(int(a) // N_OMEGA, len(SPEED_COLOURS) - 1)])
        else:
            cols.append("black")  # final pose (action -1)
    return cols


def _darker(c, f: float = 0.55):
    r, g, b = matplotlib.colors.to_rgb(c)
    return (r * f, g * f, b * f)


def _draw_track(ax, arr: np.ndarray, target, heading_px: float, scale: float = 1.0, width: float = 1.0) -> None:
    """Target, polyline, movement arrows (to the next position) and heading arrows, by speed level."""
    if target is not None:
        tu, tv = target
        ax.add_patch(Circle((tu, tv), GOAL_PX, fill=False, edgecolor="tab:purple", linewidth=1.0, zorder=8))
        ax.plot([tu], [tv], marker="x", color="tab:purple", markersize=7 * scale, mew=1.8, zorder=8)
    if not len(arr):
        return
    u, v, hd, act = arr.T
    cols = _speed_colours(act)
    ax.plot(u, v, color="0.55", linewidth=0.5, zorder=2)
    ax.plot([u[0]], [v[0]], marker="o", markersize=6 * scale, mfc="none", mec="tab:green", mew=1.5, zorder=7)
    if len(arr) > 1:  # movement: a long arrow from this position to the next
        ax.quiver(u[:-1], v[:-1], np.diff(u), np.diff(v), color=cols[:-1], alpha=0.7, angles="xy",
                  scale_units="xy", scale=1, width=0.006 * width, headwidth=3.5, headlength=4, headaxislength=3.5,
                  zorder=3)
    ok = np.isfinite(hd)
    if ok.any():  # heading: a short thin arrow of fixed length, darker shade of the same colour
        ax.quiver(u[ok], v[ok], heading_px * np.cos(hd[ok]), heading_px * np.sin(hd[ok]),
                  color=[_darker(c) for c, o in zip(cols, ok) if o], angles="xy", scale_units="xy", scale=1,
                  width=0.0022 * width, headwidth=4, headlength=4, headaxislength=3.5, zorder=4)
    ax.plot([u[-1]], [v[-1]], marker="o", markersize=3.5 * scale, color="black", zorder=7)


def _inset_corner(ax_points: np.ndarray) -> tuple[float, float]:
    """Lower-left corner (axes fraction) of the inset, in the corner farthest from the drawing."""
    size = 0.34
    corners = {(0.01, 0.01): (0.0, 0.0), (1 - size - 0.01, 0.01): (1.0, 0.0),
               (0.01, 1 - size - 0.01): (0.0, 1.0), (1 - size - 0.01, 1 - size - 0.01): (1.0, 1.0)}
    best, best_d = (0.01, 0.01), -1.0
    for pos, c in corners.items():
        d = float(np.min(np.hypot(ax_points[:, 0] - c[0], ax_points[:, 1] - c[1]))) if len(ax_points) else 1.0
        if d > best_d:
            best, best_d = pos, d
    return best


ZOOM_HALF_PX = 22.0


def _draw_path(ax, p: dict | None, title: str) -> None:
    _draw_image_frame(ax)
    ax.set_xlim(60, 580)
    ax.set_ylim(480, 0)  # v down
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.tick_params(labelsize=7)
    if not isinstance(p, dict):
        ax.text(0.5, 0.62, "no path recorded", transform=ax.transAxes, ha="center", va="center", color="0.3",
                bbox=dict(facecolor="white", edgecolor="0.6"))
        ax.set_title(title, fontsize=9)
        return
    arr = _path_array(p)
    arr = arr[np.isfinite(arr[:, 0]) & np.isfinite(arr[:, 1])]
    tgt = p.get("target")
    target = (_num(tgt[0]), _num(tgt[1])) if isinstance(tgt, (list, tuple)) and len(tgt) >= 2 else None
    _draw_track(ax, arr, target, heading_px=9.0)
    outcome = p.get("outcome", "?")
    steps = p.get("steps", max(0, len(arr) - 1))
    ax.set_title(f"{title}\n{outcome}, {steps} steps", fontsize=9)

    # Zoom on the target: the slow final approach is a few px per step, unreadable at full scale.
    if target is None or not len(arr):
        return
    tu, tv = target
    near = np.hypot(arr[:, 0] - tu, arr[:, 1] - tv) <= ZOOM_HALF_PX
    if near.sum() < 2:
        return
    pts = np.vstack([arr[:, :2], [[tu, tv]]])
    ax_pts = ax.transAxes.inverted().transform(ax.transData.transform(pts))
    x0, y0 = _inset_corner(ax_pts)
    ins = ax.inset_axes([x0, y0, 0.34, 0.34])
    _draw_image_frame(ins, labels=False)
    _draw_track(ins, arr, target, heading_px=3.0, scale=0.8, width=1.0 / 0.34)
    ins.set_xlim(tu - ZOOM_HALF_PX, tu + ZOOM_HALF_PX)
    ins.set_ylim(tv + ZOOM_HALF_PX, tv - ZOOM_HALF_PX)
    ins.set_xticks([])
    ins.set_yticks([])
    ins.text(0.03, 0.03, f"zoom x{520 / (2 * ZOOM_HALF_PX) * 0.34:.0f}", transform=ins.transAxes, fontsize=6,
             color="0.3")
    for sp in ins.spines.values():
        sp.set_edgecolor("0.3")
    ax.indicate_inset_zoom(ins, edgecolor="0.3", alpha=0.8)


def _path_legend(fig, ncol: int = 5) -> None:
    handles = [Line2D([], [], color=c, linewidth=2, label=n) for c, n in zip(SPEED_COLOURS, SPEED_NAMES)]
    handles += [
        Line2D([], [], color="0.3", linewidth=3, alpha=0.6, label="wide arrow: movement to next pose"),
        Line2D([], [], color="0.15", linewidth=0.8, label="thin arrow: heading"),
        Line2D([], [], marker="o", mfc="none", mec="tab:green", mew=1.5, linestyle="none", label="start"),
        Line2D([], [], marker="o", color="black", markersize=3.5, linestyle="none", label="final pose"),
        Line2D([], [], marker="x", color="tab:purple", mew=2, linestyle="none", label="target (4 px goal)"),
        Patch(facecolor="black", label="tripod / blind disc"),
        Patch(facecolor="0.82", edgecolor="0.15", label="outside the view"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=ncol, fontsize=7.5, frameon=False)


def _fig_first_paths(results: dict, out: Path, written: list[Path]) -> None:
    paths = [p for p in ((results.get("paths") or {}).get("first") or []) if isinstance(p, dict)][:3]
    if not paths:
        return
    n = len(paths)
    fig, axes = plt.subplots(1, n, figsize=(5.3 * n, 5.6 if n > 1 else 6.2), squeeze=False,
                             layout="constrained")
    fig.get_layout_engine().set(h_pad=0.1, hspace=0.04)  # the default pad lets the suptitle touch 2-line titles
    for i, p in enumerate(paths):
        _draw_path(axes[0][i], p, f"First agent, path {i + 1}")
    fig.suptitle("Greedy paths after first learning (paper Figs. 11-13)", fontsize=10)
    _path_legend(fig, ncol=5 if n > 1 else 3)
    _save(fig, out / FILES[4], written)


def _first_of(v) -> dict | None:
    if isinstance(v, dict):
        return v
    if isinstance(v, list):
        for p in v:
            if isinstance(p, dict):
                return p
    return None


def _fig_relearning_paths(results: dict, out: Path, written: list[Path]) -> None:
    paths = results.get("paths") or {}
    scen = sorted({k.split("/", 1)[0] for k in paths
                   if isinstance(k, str) and (k.endswith("/before") or k.endswith("/after"))},
                  key=lambda s: (s not in ("T1", "T2"), _natural_key(s)))
    rows = [(s, _first_of(paths.get(f"{s}/before")), _first_of(paths.get(f"{s}/after"))) for s in scen]
    rows = [r for r in rows if r[1] is not None or r[2] is not None][:6]
    if not rows:
        return
    fig, axes = plt.subplots(len(rows), 2, figsize=(10.6, 5.2 * len(rows) + 0.7), squeeze=False,
                             layout="constrained")
    fig.get_layout_engine().set(h_pad=0.1, hspace=0.04)  # the default pad lets the suptitle touch 2-line titles
    for i, (s, before, after) in enumerate(rows):
        name = SCENARIO_TITLES.get(s, s)
        _draw_path(axes[i][0], before, f"{name}: copied table, before re-learning")
        _draw_path(axes[i][1], after, f"{name}: after re-learning")
    fig.suptitle("Same start and target before and after re-learning (paper Figs. 14-15)", fontsize=10)
    _path_legend(fig)
    _save(fig, out / FILES[5], written)


# --------------------------------------------------------------------------------------------


def make_figures(results: dict, out_dir: Path) -> list[Path]:
    """Draw every figure whose data is present in ``results`` into ``out_dir``.

    Args:
        results: the experiment results (see the module docstring); every key is optional.
        out_dir: directory for the PNG files (created if missing).

    Returns:
        the paths of the PNG files written, in the order of ``FILES``; empty if there is no data.
    """
    out = Path(out_dir)
    results = results if isinstance(results, dict) else {}
    written: list[Path] = []
    if not results:
        return written
    out.mkdir(parents=True, exist_ok=True)
    _fig_delta_t(results, out, written)
    _fig_vs_alpha(results, out, written, key="alpha_lambda", fixed="gamma", fixed_value=0.95, group="lam",
                  group_label=r"$\lambda$", fig_nums=(7, 8), file_name=FILES[1])
    _fig_vs_alpha(results, out, written, key="alpha_gamma", fixed="lam", fixed_value=0.1, group="gamma",
                  group_label=r"$\gamma$", fig_nums=(9, 10), file_name=FILES[2])
    _fig_curves(results, out, written)
    _fig_first_paths(results, out, written)
    _fig_relearning_paths(results, out, written)
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m agent.figures results.json [out_dir]``: draw the figures of a results file."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m agent.figures results.json [out_dir]", file=sys.stderr)
        return 2
    src = Path(argv[0])
    out = Path(argv[1]) if len(argv) > 1 else src.parent
    for p in make_figures(json.loads(src.read_text()), out):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
