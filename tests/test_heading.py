"""The test heading (SPEC section 3): uniform on the floor by default, uniform in the image on request;
the compiled sampler and evaluation against the readable reference; training untouched by the choice."""
import math
from dataclasses import replace

import numpy as np
import pytest

from agent import kernel as K
from agent.config import config_from_dict, preset
from agent.reference import reference_evaluate, reference_test_start
from agent.train import TEST_SEED, evaluate, train
from worldmodel import camera as C


def _z5_straight_out(heading: int, n: int, seed: int) -> tuple[int, int]:
    """(Z5 starts, of them pointing straight out: Phi sector 0, |phi| < 30 deg) among n test starts."""
    P = K.env_params(preset("paper"))
    rng, out = np.empty(1, dtype=np.uint64), np.empty(5)
    z5 = straight = 0
    for i in range(n):
        K.episode_rng(seed, i, rng)
        assert K.sample_start_as(P, rng, -1, -1, -1, -1, 20000, heading, out) >= 0
        _, _, _, r, d, theta, phi = K.observe(out[0], out[1], out[2], out[3], out[4], P)
        _, zr, _, _, ph = K.classes(d, r, math.hypot(out[3] - P.cx, out[4] - P.cy), theta, phi, P)
        if zr == 4:
            z5 += 1
            straight += ph == 0
    return z5, straight


def _floor_uniform_fraction_closed_form() -> float:
    """Floor-uniform headings seen in the image: the mirror scales the radial component of a direction
    by dr/drho and the tangential one by r/rho, so |phi| < 30 deg exactly when the floor angle to
    the radial satisfies |beta| < atan(tan 30 deg * rho (dr/drho) / r). Averaged over Z5's image area."""
    cam = preset("paper").camera
    r = np.linspace(210.0, 240.0, 20001)[1:-1]
    rho = C.floor_radius(r, cam.height_m, cam.xi, cam.g_px)
    k = C.radius_slope(rho, cam.height_m, cam.xi, cam.g_px) * rho / r
    share = np.arctan(k * math.tan(math.pi / 6)) / math.pi
    return float((share * r).sum() / r.sum())


def test_z5_starts_pointing_straight_out_under_each_measure():
    # SPEC section 3: 16.6% of Z5 starts point straight out with image-uniform headings, 7.9% with
    # floor-uniform ones. Each figure is checked within 4 binomial standard deviations.
    want = {K.HEADING_IMAGE: 1.0 / 6.0, K.HEADING_FLOOR: _floor_uniform_fraction_closed_form()}
    assert want[K.HEADING_FLOOR] == pytest.approx(0.079, abs=0.0005)
    for heading, p in want.items():
        z5, straight = _z5_straight_out(heading, 20000, 0x5EED)
        assert z5 > 4000  # Z5 is about 23% of the ring's area
        sd = math.sqrt(p * (1 - p) / z5)
        assert abs(straight / z5 - p) < 4 * sd, (K.HEADING_MEASURES[heading], straight / z5, p)


def test_both_measures_give_each_test_the_same_position_and_target():
    P = K.env_params(preset("paper"))
    rng, a, b = np.empty(1, dtype=np.uint64), np.empty(5), np.empty(5)
    differs = 0
    for i in range(300):
        K.episode_rng(TEST_SEED, i, rng)
        K.sample_start_as(P, rng, -1, -1, -1, -1, 20000, K.HEADING_FLOOR, a)
        K.episode_rng(TEST_SEED, i, rng)
        K.sample_start_as(P, rng, -1, -1, -1, -1, 20000, K.HEADING_IMAGE, b)
        np.testing.assert_allclose(a[[0, 1, 3, 4]], b[[0, 1, 3, 4]], rtol=0, atol=1e-12)
        differs += abs(K.wrap(a[2] - b[2])) > 1e-3
    assert differs > 250  # the headings are not the same


def test_training_sampler_keeps_the_image_heading():
    """Training's starts (``sample_start``) draw exactly what they drew before the test heading existed."""
    P = K.env_params(preset("paper"))
    for want in ((-1, -1, -1, -1), (3, 2, 1, -1), (5, 4, 3, 2)):
        r1, r2 = K.new_rng(11), K.new_rng(11)
        o1, o2 = np.empty(5), np.empty(5)
        for _ in range(50):
            s1 = K.sample_start(P, r1, *want, 20000, o1)
            s2 = K.sample_start_as(P, r2, *want, 20000, K.HEADING_IMAGE, o2)
            assert s1 == s2 and np.array_equal(o1, o2)


@pytest.mark.parametrize("heading", ["floor", "image"])
def test_reference_starts_equal_the_kernels(heading):
    P = K.env_params(preset("paper"))
    code = K.HEADING_MEASURES.index(heading)
    r1, r2, out = np.empty(1, dtype=np.uint64), np.empty(1, dtype=np.uint64), np.empty(5)
    for i in range(200):
        K.episode_rng(TEST_SEED, i, r1)
        K.episode_rng(TEST_SEED, i, r2)
        s = K.sample_start_as(P, r1, -1, -1, -1, -1, 20000, code, out)
        s_ref, start = reference_test_start(P, r2, heading, 20000)
        assert s == s_ref and tuple(out) == start and r1[0] == r2[0]


@pytest.fixture(scope="module")
def learned():
    cfg = preset("paper")
    return cfg, train(cfg, 1, max_episodes=6000).q


@pytest.mark.parametrize("heading", ["floor", "image"])
def test_compiled_evaluation_equals_the_reference(learned, heading):
    cfg, q = learned
    flags = np.zeros(300, dtype=np.int64)
    ev = evaluate(q, cfg, 300, TEST_SEED, flags=flags, heading=heading)
    counts, ref_flags = reference_evaluate(q, cfg, 300, TEST_SEED, heading)
    assert ev.outcomes == counts and flags.tolist() == ref_flags
    assert ev.heading == heading and ev.to_dict()["test_heading"] == heading
    assert 0 < ev.successes < 300


def test_the_default_is_floor_and_the_config_chooses(learned):
    cfg, q = learned
    assert cfg.evaluation.test_heading == "floor"
    image_cfg = config_from_dict({"evaluation": {"test_heading": "image"}})
    assert image_cfg.evaluation.test_heading == "image"
    assert evaluate(q, cfg, 300).to_dict() == evaluate(q, cfg, 300, heading="floor").to_dict()
    assert evaluate(q, image_cfg, 300).to_dict() == evaluate(q, cfg, 300, heading="image").to_dict()
    with pytest.raises(ValueError, match="evaluation.test_heading"):
        config_from_dict({"evaluation": {"test_heading": "camera"}})
    with pytest.raises(ValueError, match="heading"):
        evaluate(q, cfg, 10, heading="sideways")


def test_learning_does_not_depend_on_the_test_heading():
    cfg = preset("paper")
    cfg = replace(cfg, evaluation=replace(cfg.evaluation, checkpoint_every=1000, checkpoint_tests=200))
    image = replace(cfg, evaluation=replace(cfg.evaluation, test_heading="image"))
    a, b = train(cfg, 2, max_episodes=3000), train(image, 2, max_episodes=3000)
    assert np.array_equal(a.q, b.q) and (a.episodes, a.steps) == (b.episodes, b.steps)
    assert [c.episode for c in a.curve] == [c.episode for c in b.curve]  # only the checkpoints' starts differ


def test_a_saved_policy_says_which_heading_its_success_was_measured_on(tmp_path, capsys):
    from agent.cli import main
    from agent.policy_file import load_policy
    out = tmp_path / "p.npz"
    assert main(["train", "--max-episodes", "200", "--tests", "200", "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    rec = load_policy(out)
    assert rec.notes["test_heading"] == "floor" and rec.success_tests == 200
