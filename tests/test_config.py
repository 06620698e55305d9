"""The configuration: the paper preset is SPEC exactly; TOML loading names what is wrong."""
import math

import pytest

from agent.config import PRESETS, config_from_dict, load_config, preset
from worldmodel.camera import CameraConfig


def test_paper_preset_is_spec():
    c = preset("paper")
    assert (c.camera.height_m, c.camera.xi, c.camera.g_px, c.camera.r_blind_px, c.camera.r_rim_px) == (1.8, 0.9, 328.64, 10, 240)
    assert (c.robot.noise, c.robot.noise_v_rel, c.robot.noise_w_rel, c.robot.noise_w_abs_deg_s) == (False, 0.05, 0.05, 2.0)
    assert c.state.d_edges_px == (4, 8, 12, 30, 60, 120, 240) and c.state.zone_edges_px == (10, 40, 100, 160, 210, 240)
    assert (c.state.first_target_zone, c.state.theta_sectors, c.state.phi_sectors) == (1, 8, 6)
    assert c.actions.v_mps == (0.08, 0.2, 0.5) and c.actions.w_deg_s == (-60, -30, 0, 30, 60) and c.actions.dt_s == 0.5
    r = c.reward
    assert (r.success, r.failure, r.shaping_scale, r.level_span, r.tripod_along_arc, r.max_steps) == (10, -60, 0.25, 2, True, 200)
    assert r.wanted_level == (1, 1, 2, 2, 3, 3, 3)
    s = c.sarsa
    assert (s.alpha, s.gamma, s.lam, s.traces, s.mirror_sharing) == (0.5, 0.95, 0.02, "paper", False)
    assert (c.epsilon.floor, c.epsilon.amplitude, c.epsilon.tau_episodes) == (0.01, 0.29, 4000)
    assert c.epsilon.at(0) == pytest.approx(0.30) and c.epsilon.at(4000) == pytest.approx(0.01 + 0.29 / math.e)
    lem = c.lem
    assert (lem.missions, lem.delta_t, lem.cap_factor, lem.zone_order, lem.skip_empty, lem.polish_episodes) == \
        ("first", 14, 10, (2, 1, 3, 0, 4), True, 0)
    assert (c.evaluation.tests, c.evaluation.report_tests, c.evaluation.keep_best) == (200, 2000, False)
    assert c.state.n_nonterminal == 6720


def test_paper_relearning_preset():
    c = preset("paper-relearn")
    assert c.lem.missions == "distance" and c.lem.delta_t == 2000 and not c.adopt.enabled
    assert (c.epsilon.floor, c.epsilon.amplitude) == (0.01, 0.09) and c.evaluation.keep_best
    assert (c.sarsa.alpha, c.sarsa.gamma, c.sarsa.lam) == (0.5, 0.95, 0.02)


def test_every_preset_builds_and_differs_in_name():
    names = [preset(n).name for n in PRESETS]
    assert sorted(names) == sorted(PRESETS)


def test_toml_overrides_and_errors(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('preset = "paper"\nname = "mine"\n[sarsa]\nlam = 0.1\n[lem]\ndelta_t = 12\n[camera]\nheight_m = 2\n')
    c = load_config(f)
    assert (c.name, c.sarsa.lam, c.lem.delta_t, c.camera.height_m) == ("mine", 0.1, 12, 2.0)
    for text, needle in [("[sarsa]\nalpah = 1\n", "sarsa.alpah"), ("[nope]\nx = 1\n", "[nope]"),
                         ("[lem]\ndelta_t = 0\n", "lem.delta_t"), ("[reward]\ntripod_along_arc = 1\n", "reward.tripod_along_arc"),
                         ("[state]\nzone_edges_px = 3\n", "state.zone_edges_px"), ("x = [", "not valid TOML"),
                         ('preset = "nope"\n', "unknown preset")]:
        f.write_text(text)
        with pytest.raises(ValueError, match=needle.replace("[", r"\[")):
            load_config(f)
    with pytest.raises(ValueError, match="no such configuration file"):
        load_config(tmp_path / "missing.toml")


def test_cross_section_checks():
    with pytest.raises(ValueError, match="wanted_level"):
        config_from_dict({"reward": {"wanted_level": [1, 2]}})
    with pytest.raises(ValueError, match="zone_edges_px"):
        config_from_dict({"state": {"zone_edges_px": [12, 40, 100, 160, 210, 240]}})


def test_a_mirror_that_cannot_reach_the_rim_is_refused():
    with pytest.raises(ValueError, match="camera.g_px"):
        CameraConfig(g_px=150.0)
