"""agent.figures: every figure is written as a valid PNG, and absent data is skipped."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.figures import FILES, make_figures

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _stats(ep: float, succ: float) -> dict:
    return {"seeds": 3, "episodes_mean": ep, "episodes_std": 0.05 * ep,
            "success_mean": succ, "success_std": 0.015,
            "success_200_mean": succ + 0.005, "success_200_std": 0.02}


def _path(start, target, steps: int, outcome: str = "success") -> dict:
    """A plausible path: the robot turns toward the target and slows down as it gets near."""
    u, v, hd = start
    tu, tv = target
    rows = []
    for _ in range(steps):
        d = math.hypot(tu - u, tv - v)
        err = math.atan2(tv - v, tu - u) - hd
        err = (err + math.pi) % (2 * math.pi) - math.pi
        i_w = int(np.clip(round(err / math.radians(30)), -2, 2)) + 2
        i_v = 2 if d > 60 else (1 if d > 16 else 0)
        rows.append([u, v, hd, 5 * i_v + i_w])
        hd += math.radians(30) * (i_w - 2) * 0.5
        step = (3.0, 8.0, 25.0)[i_v]
        u += step * math.cos(hd)
        v += step * math.sin(hd)
        if math.hypot(tu - u, tv - v) <= 4:
            break
    rows.append([u, v, hd, -1])
    return {"target": [tu, tv], "path": rows, "outcome": outcome, "steps": len(rows) - 1}


def synthetic_results() -> dict:
    delta_t = [dict(delta_t=dt, alpha=0.5, gamma=0.95, lam=0.02,
                    **_stats(1200 * dt, min(0.97, 0.80 + 0.012 * dt))) for dt in (2, 6, 10, 14, 18)]
    alpha_lambda = [dict(alpha=a, gamma=0.95, lam=lam, delta_t=14,
                         **_stats(15000 + 20000 * lam + 4000 * abs(a - 0.5), 0.93 + 0.1 * lam - 0.05 * abs(a - 0.5)))
                    for lam in (0.02, 0.1, 0.3) for a in (0.1, 0.3, 0.5, 0.7, 0.9)]
    alpha_gamma = [dict(alpha=a, gamma=g, lam=0.1, delta_t=14,
                        **_stats(10000 + 8000 * g + 3000 * abs(a - 0.5), 0.75 + 0.2 * g - 0.05 * abs(a - 0.5)))
                   for g in (0.5, 0.8, 0.95) for a in (0.1, 0.5, 0.9)]

    def curve(start, end, n, tau, e0=0.0):
        eps = np.linspace(0, n, 9)
        return [[float(e + e0), float(end - (end - start) * math.exp(-e / tau)), 0.02] for e in eps]

    curves = {"first/paper": curve(0.05, 0.95, 16000, 3000), "first/tuned": curve(0.05, 0.975, 12000, 2000)}
    for s, jump in (("T1", 0.93), ("T2", 0.9), ("T6", 0.15)):
        curves[f"{s}/paper-relearn"] = curve(jump, 0.96, 14000, 3000)
        curves[f"{s}/short-relearn"] = curve(jump, 0.955, 4000, 800)
        curves[f"{s}/zero"] = curve(0.05, 0.95, 16000, 3000)
    paths = {
        "first": [_path((470, 120, math.pi), (200, 250), 60),
                  _path((200, 400, -math.pi / 2), (420, 260), 60)],
        "T1/before": [_path((500, 300, 0.5), (300, 160), 8, outcome="timeout")],
        "T1/after": [_path((500, 300, 0.5), (300, 160), 60)],
    }
    return {"parameter_study": {"delta_t": delta_t, "alpha_lambda": alpha_lambda, "alpha_gamma": alpha_gamma},
            "curves": curves, "paths": paths}


def _assert_png(p: Path) -> None:
    assert p.is_file(), p
    assert p.read_bytes()[:8] == PNG_SIGNATURE, p
    img = cv2.imread(str(p))
    assert img is not None and img.size > 0, p
    h, w = img.shape[:2]
    assert 200 <= w <= 4000 and 200 <= h <= 4000, (p, img.shape)
    assert img.std() > 1.0, f"{p} looks blank"


def test_all_figures_written(tmp_path):
    out = tmp_path / "figs"
    written = make_figures(synthetic_results(), out)
    assert [p.name for p in written] == list(FILES)
    for p in written:
        assert p.parent == out
        _assert_png(p)


def test_empty_results_give_no_figures(tmp_path):
    assert make_figures({}, tmp_path / "none") == []
    assert not (tmp_path / "none").exists() or not any((tmp_path / "none").iterdir())


@pytest.mark.parametrize("section,expected", [
    ("parameter_study", {FILES[0], FILES[1], FILES[2]}),
    ("curves", {FILES[3]}),
    ("paths", {FILES[4], FILES[5]}),
])
def test_only_present_sections_are_drawn(tmp_path, section, expected):
    res = {section: synthetic_results()[section]}
    written = make_figures(res, tmp_path)
    assert {p.name for p in written} == expected
    for p in written:
        _assert_png(p)


def test_partial_sections_are_skipped(tmp_path):
    full = synthetic_results()
    res = {"parameter_study": {"delta_t": full["parameter_study"]["delta_t"], "alpha_gamma": []},
           "curves": {},
           "paths": {"T1/after": full["paths"]["T1/after"]}}
    written = make_figures(res, tmp_path)
    assert {p.name for p in written} == {FILES[0], FILES[5]}
    for p in written:
        _assert_png(p)
