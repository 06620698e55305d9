"""LEM: the missions, their order, empty missions, start sampling, the shift rule (SPEC section 4)."""
import numpy as np
import pytest

from agent import kernel as K
from agent.config import preset
from agent.lem import (combination_reachable, distance_missions, first_missions, first_shift,
                       missions_for, shift_due)
from agent.state import StateConfig

S = StateConfig()
ORDER = (2, 1, 3, 0, 4)


def test_first_learning_has_1120_missions_of_six_states():
    ms = first_missions(S, ORDER)
    assert len(ms) == 1120 and all(m.size == 6 for m in ms)
    rows = sorted(r for m in ms for r in range(m.lo, m.hi))
    assert rows == list(range(960, 7680))  # a partition of the 6720 non-terminal states


def test_312_missions_are_empty():
    ms = first_missions(S, ORDER)
    assert sum(not m.reachable for m in ms) == 312
    combos = {(d, zr, zt) for d in range(1, 8) for zr in range(5) for zt in range(4)}
    assert sum(not combination_reachable(S, *c) for c in combos) == 39


def test_known_empty_and_boundary_cases():
    # D4 with the robot in Z1 and the target in Z5: the zones are 170 px apart.
    assert not combination_reachable(S, 1, 0, 3)
    # Z1 robot (r <= 40) and Z3 target (r > 100): the gap of 60 px only touches D30's upper edge.
    assert not combination_reachable(S, 4, 0, 1)
    assert combination_reachable(S, 5, 0, 1)
    # D240 needs r_R + r_T > 240.
    assert not combination_reachable(S, 7, 0, 1) and combination_reachable(S, 7, 0, 3)


def test_mission_order():
    ms = first_missions(S, ORDER)
    first = ms[0]
    assert (first.d, first.theta, first.zr, first.zt) == (1, 0, 2, 1)  # D4, Theta 0, Z3, Z3
    # D ascending, then |Theta| ascending
    keys = [(m.d, min(m.theta, 8 - m.theta)) for m in ms]
    assert keys == sorted(keys)
    # within D4 and Theta 0: Z_R in the order Z3, Z2, Z4, Z1, Z5
    zr_seq = [m.zr for m in ms if m.d == 1 and m.theta == 0]
    assert [z for i, z in enumerate(zr_seq) if i == 0 or zr_seq[i - 1] != z] == [2, 1, 3, 0, 4]
    # +45 before -45
    d1 = [m.theta for m in ms if m.d == 1 and m.zr == 2 and m.zt == 1]
    assert d1 == [0, 1, 7, 2, 6, 3, 5, 4]


def test_relearning_missions_by_distance():
    ms = distance_missions(S)
    assert [m.d for m in ms] == list(range(1, 8)) and all(m.size == 960 for m in ms)
    assert missions_for(preset("paper-relearn")) == ms


@pytest.mark.parametrize("k", [0, 5, 100, 400, 700, 1100])
def test_sampled_starts_lie_in_their_mission(k):
    cfg = preset("paper")
    P = K.env_params(cfg)
    m = first_missions(S, ORDER)[k]
    if not m.reachable:
        m = next(x for x in first_missions(S, ORDER)[k:] if x.reachable)
    rng = K.new_rng(k)
    out = np.empty(5)
    for _ in range(50):
        s = K.sample_start(P, rng, m.d, m.zr, m.zt, m.theta, 20000, out)
        assert m.lo <= s < m.hi
        u, v, hd, r, d, theta, phi = K.observe(out[0], out[1], out[2], out[3], out[4], P)
        rt = float(np.hypot(out[3] - 320.0, out[4] - 240.0))
        assert cfg.state.encode(d, r, rt, theta, phi) == s


def test_every_reachable_mission_can_be_sampled():
    P = K.env_params(preset("paper"))
    rng = K.new_rng(11)
    out = np.empty(5)
    missing = [m for m in first_missions(S, ORDER) if m.reachable
               and K.sample_start(P, rng, m.d, m.zr, m.zt, m.theta, 20000, out) < 0]
    assert missing == []


def test_shift_rule_equation_three():
    a, g = 0.5, 0.95  # eps_k = 0.5 * 0.05 / 0.95 |V| = 0.02632 |V|
    assert shift_due(100.0, 97.5, a, g) and not shift_due(100.0, 97.3, a, g)
    assert shift_due(-100.0, -97.5, a, g)  # absolute values: negative missions shift too
    assert not shift_due(0.0, 0.0, a, g)


def test_shift_on_a_constructed_value_sequence():
    v = [0.0, 5.0, 8.0, 9.5, 10.2, 10.5, 10.6, 10.65, 10.7, 10.72]
    # eps_k = 0.5 * 0.05 / 0.95 |V(t)| = 0.0263 |V(t)|; Delta_t = 3.
    # t=3..6: |9.5-0|, |10.2-5|, |10.5-8|, |10.6-9.5| = 1.1 all too large;
    # t=7: |10.65-10.2| = 0.45 > 0.2803; t=8: |10.7-10.5| = 0.2 < 0.2816 -> shift at 8
    assert first_shift(v, 3, 30, 0.5, 0.95) == (8, "shift")


def test_safeguard_cap():
    v = [float(i * i) for i in range(50)]  # never flattens
    assert first_shift(v, 3, 30, 0.5, 0.95) == (30, "cap")
