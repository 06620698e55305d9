"""Fiducial tags on the robots (simworld.tags): configuration, rendering read back by cv2.aruco
against the ground truth, the untagged robot unchanged, and the printable sheet (odvs-sim tags)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from bench.tag_range import detector_parameters, read_tags
from simworld import cli
from simworld.render import Renderer, tag_corners_px
from simworld.tags import DEFAULT_TAG_FAMILY, DEFAULT_TAG_SIZE_M, TAG_FAMILIES, dictionary, tag_cells
from simworld.world import RobotSpec, WorldConfig, camera_view, to_world, world_from_dict


def _dict(**robot):
    return {"world": {"seed": 0}, "camera": [{"id": "va1"}],
            "robot": [{"id": "r1", "tag_id": 400, **robot}, {"id": "r2", "x_m": 1.0, "tag_id": 401}]}


def _pose_at(pose, r_px: float, az: float, heading: float):
    """World pose of a robot centred at image radius r_px, image azimuth az, heading relative to the radius."""
    rho = float(pose.camera.floor_radius(r_px))
    return tuple(float(t) for t in to_world(pose, rho * math.cos(az), rho * math.sin(az), az + heading))


# --- the families are OpenCV's ---------------------------------------------------------------------------
def test_every_family_is_the_opencv_dictionary_it_names():
    for name, fam in TAG_FAMILIES.items():
        d = dictionary(name)
        assert (d.bytesList.shape[0], d.markerSize) == (fam.ids, fam.bits), name
    cells = tag_cells(DEFAULT_TAG_FAMILY, 400)
    assert cells.shape == (8, 8) and cells[0].all() and cells[-1].all() and cells[:, 0].all() and cells[:, -1].all()
    assert not cells.flags.writeable
    img = cv2.aruco.generateImageMarker(dictionary(DEFAULT_TAG_FAMILY), 400, 8, borderBits=1)
    assert np.array_equal(cells, img < 128)


# --- configuration ------------------------------------------------------------------------------------------
def test_tags_load_with_world_and_robot_defaults():
    w = world_from_dict(_dict(), "w.toml")
    assert [(r.tag_id, r.tag_family, r.tag_size_m) for r in w.robots] == [
        (400, DEFAULT_TAG_FAMILY, DEFAULT_TAG_SIZE_M), (401, DEFAULT_TAG_FAMILY, DEFAULT_TAG_SIZE_M)]
    data = _dict(tag_family="aruco_4x4_50", tag_id=7)
    data["world"].update(tag_family="apriltag_16h5", tag_size_m=0.12)
    data["robot"][1]["tag_id"] = 3
    w = world_from_dict(data, "w.toml")
    assert [(r.tag_id, r.tag_family, r.tag_size_m) for r in w.robots] == [(7, "aruco_4x4_50", 0.12), (3, "apriltag_16h5", 0.12)]
    assert RobotSpec().tag_id is None  # no tag unless asked: the body alone


@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d["robot"][0].update(tag_family="apriltag_99h1"),
     "w.toml: robot[0].tag_family: unknown tag family 'apriltag_99h1'; known: apriltag_16h5"),
    (lambda d: d["world"].update(tag_family="DICT_APRILTAG_36h11"), "w.toml: world.tag_family: unknown tag family"),
    (lambda d: d["robot"][1].update(tag_id=400), "w.toml: robot[1].tag_id: 400 already used by robot[0]"),
    (lambda d: d["robot"][0].update(tag_id=587), "w.toml: robot[0].tag_id: out of range for apriltag_36h11 (ids 0-586), got 587"),
    (lambda d: d["robot"][0].update(tag_id=60, tag_family="aruco_4x4_50"), "w.toml: robot[0].tag_id: out of range for aruco_4x4_50"),
    (lambda d: d["robot"][0].update(tag_id=-1), "w.toml: robot[0].tag_id: expected an integer >= 0"),
    (lambda d: d["robot"][0].update(tag_id=1.5), "w.toml: robot[0].tag_id: expected an integer"),
    (lambda d: d["robot"][0].update(tag_size_m=0.2), "w.toml: robot[0].tag_size_m: the tag's paper (0.25 m with its "
                                                     "quiet zone) must lie on the body (radius_m 0.15: at most 0.1697 m)"),
    (lambda d: d["world"].update(tag_size_m=0.0), "w.toml: world.tag_size_m: expected a number > 0"),
    (lambda d: d["robot"][0].update(tag=1), "w.toml: robot[0].tag: unknown key"),
])
def test_bad_tags_are_refused_naming_the_key(mutate, needle):
    data = _dict()
    world_from_dict(data, "w.toml")  # the unmutated layout is valid
    mutate(data)
    with pytest.raises(ValueError) as exc:
        world_from_dict(data, "w.toml")
    assert needle in str(exc.value)


def test_the_example_and_the_errors_of_docs_tags_md_are_what_the_loader_does(tmp_path, capsys):
    import re
    import tomllib
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "tags.md").read_text()
    example = tomllib.loads(re.search(r"```toml\n(.*?)```", page, re.S).group(1))
    w = world_from_dict({**example, "camera": [{"id": "va1"}]}, "w.toml")
    assert [(r.id, r.tag_id, r.tag_size_m) for r in w.robots] == [("r1", 400, 0.165), ("r2", 401, 0.165)]
    shown = re.search(r"exits with 3:\n\n```\n(.*?)```", page, re.S).group(1).splitlines()
    bad = [{"id": "r2", "tag_id": 400}, {"id": "r1", "tag_id": 400, "tag_family": "apriltag_99h1"},
           {"id": "r1", "tag_id": 587}]
    assert len(shown) == len(bad)
    for line, robot in zip(shown, bad):
        robots = [{"id": "r1", "tag_id": 400}, robot] if robot["id"] == "r2" else [robot]
        path = tmp_path / "w.toml"
        path.write_text('[[camera]]\nid = "va1"\n' + "".join(
            "[[robot]]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in r.items()) for r in robots))
        assert cli.main(["run", "--world", str(path), "--listen", "tcp/127.0.0.1:1"]) == 3
        err = capsys.readouterr().err.strip()
        assert err.startswith(line.removesuffix("...").rstrip(", .")), (line, err)


def test_dataclasses_refuse_bad_tags_naming_the_key():
    with pytest.raises(ValueError, match=r"robot\.tag_family: unknown tag family 'x'"):
        RobotSpec(tag_id=1, tag_family="x")
    with pytest.raises(ValueError, match=r"robot\.tag_id: out of range for apriltag_16h5 \(ids 0-29\)"):
        RobotSpec(tag_id=30, tag_family="apriltag_16h5")
    with pytest.raises(ValueError, match=r"world\.robots\[1\]\.tag_id: 5 already used by world\.robots\[0\]"):
        WorldConfig(cameras=world_from_dict(_dict(), "w").cameras,
                    robots=(RobotSpec(id="a", tag_id=5), RobotSpec(id="b", tag_id=5)))
    RobotSpec(radius_m=0.05, tag_size_m=0.5)  # no tag: its size is not checked


def test_a_bad_world_file_exits_3_from_odvs_sim_run(tmp_path, capsys):
    bad = tmp_path / "w.toml"
    bad.write_text('[[camera]]\nid = "va1"\n[[robot]]\nid = "r1"\ntag_id = 1\ntag_family = "qr"\n')
    assert cli.main(["run", "--world", str(bad), "--listen", "tcp/127.0.0.1:1"]) == 3
    err = capsys.readouterr().err
    assert "w.toml: robot[0].tag_family: unknown tag family 'qr'" in err and "Traceback" not in err


# --- rendering ------------------------------------------------------------------------------------------------
# A fixed scene per demo camera, rendered by the renderer before tags existed (same world, poses
# and seeds): the sha256 of each frame. An untagged robot must still render bit for bit the same.
UNTAGGED_GOLDEN = {
    "va1": "45f1d895fb287cea1b264c1ef6622e3dfc587ded5c86527854505450855db4cb",
    "va2": "9430f25de2da17511adec8af8a164aadfc61a13825e29aec897b2efa464b139d",
    "va3": "96e806b2036f050806aca320f060a9b28d95c47d6cf35e6079c72578635c2c03",
}


def _golden_scene(demo, pose):
    spec = demo.robots[0]
    robots = [(spec, *to_world(pose, 1.2, 0.7, 0.4)), (dataclasses.replace(spec, id="r2"), *to_world(pose, -2.5, 1.0, 2.0)),
              (dataclasses.replace(spec, id="r3"), *to_world(pose, 0.05, -0.1, -1.0))]  # one over the blind disc
    return [(s, float(x), float(y), float(yaw)) for s, x, y, yaw in robots]


def test_an_untagged_robot_renders_exactly_as_before(demo, renderers):
    for pose in demo.cameras:
        img = renderers[pose.id].render(_golden_scene(demo, pose), np.random.default_rng(7))
        assert hashlib.sha256(img.tobytes()).hexdigest() == UNTAGGED_GOLDEN[pose.id], pose.id


def test_the_tag_changes_only_the_pixels_of_its_paper(demo):
    pose = dataclasses.replace(demo.cameras[0], noise_sigma=0.0)
    rend = Renderer(pose, demo)
    plain = demo.robots[0]
    tagged = dataclasses.replace(plain, tag_id=400)
    x, y, yaw = _pose_at(pose, 60.0, 0.3, 0.5)
    a = rend.render([(plain, x, y, yaw)], np.random.default_rng(0))
    b = rend.render([(tagged, x, y, yaw)], np.random.default_rng(0))
    changed = np.any(a != b, axis=2)
    ii, jj = np.nonzero(changed)
    _, u, v, _ = camera_view(pose, x, y, yaw)
    corners = tag_corners_px(pose, tagged, x, y, yaw)
    reach = np.max(np.hypot(*(corners - [u, v]).T)) * 10 / 8 + 1.5  # the paper's half diagonal, and a pixel
    assert len(ii) > 100 and np.max(np.hypot(jj + 0.5 - u, ii + 0.5 - v)) <= reach
    grey = b[changed].astype(int)
    assert grey.min() < 60 and grey.max() > 200  # black cells and white paper


# Where the tag is read (docs/tags.md, bench.tag_range on va1, 0.165 m): every frame out to r = 100 px,
# 88% at 100-120 px, none beyond 200 px. Centre error: p95 0.21 px there; the bound is 0.5 px.
READ_AT = (40.0, 90.0, 110.0)


@pytest.mark.parametrize("r_px", READ_AT)
def test_a_tag_reads_back_where_the_table_says(demo, renderers, r_px):
    pose = demo.cameras[0]
    spec = dataclasses.replace(demo.robots[0], tag_id=400)
    det = cv2.aruco.ArucoDetector(dictionary(DEFAULT_TAG_FAMILY), detector_parameters("tuned"))
    rng = np.random.default_rng(11)
    for k in range(4):  # four azimuths and headings
        x, y, yaw = _pose_at(pose, r_px, 0.4 + k * math.pi / 2, k * 1.1)
        ids, corners = read_tags(det, renderers["va1"].render([(spec, x, y, yaw)], rng))
        assert ids == [400], (r_px, k, ids)
        _, u, v, heading = camera_view(pose, x, y, yaw)
        cu, cv_ = corners[0].mean(axis=0)
        assert math.hypot(cu - u, cv_ - v) < 0.5, (r_px, k)
        np.testing.assert_allclose(corners[0], tag_corners_px(pose, spec, x, y, yaw), atol=1.5)
        ax = (corners[0][1] - corners[0][0]) + (corners[0][2] - corners[0][3])
        assert math.cos(math.atan2(ax[1], ax[0]) - heading) > math.cos(math.radians(5)), (r_px, k)


def test_reading_stops_where_the_table_says(demo, renderers):
    pose = demo.cameras[0]
    spec = dataclasses.replace(demo.robots[0], tag_id=400)
    det = cv2.aruco.ArucoDetector(dictionary(DEFAULT_TAG_FAMILY), detector_parameters("tuned"))
    rng = np.random.default_rng(12)
    for k in range(4):
        x, y, yaw = _pose_at(pose, 205.0, 0.4 + k * math.pi / 2, k * 1.1)
        ids, _ = read_tags(det, renderers["va1"].render([(spec, x, y, yaw)], rng))
        assert ids == [], (k, ids)  # too small to read, and never another id


def test_two_tagged_robots_in_one_view_read_as_themselves(demo, renderers):
    pose = demo.cameras[0]
    a = dataclasses.replace(demo.robots[0], tag_id=400)
    b = dataclasses.replace(demo.robots[0], id="r2", tag_id=401)
    pa, pb = _pose_at(pose, 60.0, 0.2, 0.0), _pose_at(pose, 80.0, 2.5, 2.0)
    det = cv2.aruco.ArucoDetector(dictionary(DEFAULT_TAG_FAMILY), detector_parameters("tuned"))
    ids, corners = read_tags(det, renderers["va1"].render([(a, *pa), (b, *pb)], np.random.default_rng(3)))
    assert sorted(ids) == [400, 401]
    for spec, p in ((a, pa), (b, pb)):
        _, u, v, _ = camera_view(pose, *p)
        assert np.hypot(*(corners[ids.index(spec.tag_id)].mean(axis=0) - [u, v])) < 1.5


def test_a_tag_at_the_rim_or_over_the_blind_disc_stays_inside_the_ring(demo):
    pose = dataclasses.replace(demo.cameras[0], noise_sigma=0.0)
    rend = Renderer(pose, demo)
    spec = dataclasses.replace(demo.robots[0], tag_id=400)
    bg = rend.render([], np.random.default_rng(0))
    for x, y in ((4.5, 0.0), (0.0, 0.02)):
        img = rend.render([(spec, x, y, 0.3)], np.random.default_rng(0))
        assert np.array_equal(img[~rend.ring_mask], bg[~rend.ring_mask])


def test_a_mirrored_camera_shows_the_tag_mirrored_and_flipping_the_frame_reads_it(demo):
    pose = demo.cameras[0]
    flipped = dataclasses.replace(pose, camera=dataclasses.replace(pose.camera, mirrored=True))
    spec = dataclasses.replace(demo.robots[0], tag_id=400)
    x, y, yaw = _pose_at(pose, 60.0, 0.5, 0.3)
    det = cv2.aruco.ArucoDetector(dictionary(DEFAULT_TAG_FAMILY), detector_parameters("tuned"))
    img = Renderer(flipped, demo).render([(spec, x, y, yaw)], np.random.default_rng(0))
    assert read_tags(det, img)[0] != [400]  # as a raw catadioptric image: mirrored
    assert read_tags(det, np.ascontiguousarray(img[:, ::-1]))[0] == [400]


def test_the_bench_runs_and_reports_every_band(capsys):
    from bench import tag_range

    assert tag_range.main(["--sizes", "0.165", "--frames", "2", "--band-px", "60", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    rows = res["rows"]
    assert [r["size_m"] for r in rows] == [0.165] * len(rows) and len(rows) == 4
    assert rows[0]["read_rate"] == 1.0 and rows[-1]["read_rate"] == 0.0 and rows[0]["centre_px"]["max"] < 0.5
    assert res["reach"]["0.165"]["r_px"] in [r["r_hi_px"] for r in rows[:-1]] and res["render_ms"]["with_tag"]["n"] == 8
    assert "r px" in tag_range.format_report(res)


# --- the printable sheet -------------------------------------------------------------------------------------
def test_the_sheet_decodes_to_the_asked_ids_at_the_stated_dpi(tmp_path, capsys):
    out = tmp_path / "tags.png"
    assert cli.main(["tags", "--ids", "400,401,402-403", "--size-mm", "30", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"wrote {out}: 4 tags of apriltag_36h11 (ids 400, 401, 402, 403), black square 30.0 mm (354 px)" in text
    assert "1 A4 page, 2480 x 3508 px at 300 dpi = 210.0 x 297.0 mm: print at 100%" in text
    data = out.read_bytes()
    phys = data.index(b"pHYs")
    ppm = int.from_bytes(data[phys + 4:phys + 8], "big")
    assert round(ppm * 0.0254) == 300 and data[phys + 12] == 1  # pixels per metre, unit: metre
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary(DEFAULT_TAG_FAMILY)).detectMarkers(img)
    assert sorted(ids.ravel().tolist()) == [400, 401, 402, 403]
    side = np.hypot(*(corners[0][0][1] - corners[0][0][0]))
    assert side == pytest.approx(30.0 / 25.4 * 300, abs=2)  # 30 mm at 300 dpi


def test_a_sheet_of_many_tags_takes_several_pages(tmp_path, capsys):
    out = tmp_path / "t.png"
    assert cli.main(["tags", "--ids", "10-15", "--size-mm", "65", "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["out"] == [str(out), str(tmp_path / "t-2.png")] and info["paper"] == "A4" and info["pages"] == 2
    found = []
    for path in info["out"]:
        _, ids, _ = cv2.aruco.ArucoDetector(dictionary(DEFAULT_TAG_FAMILY)).detectMarkers(cv2.imread(path, 0))
        found += ids.ravel().tolist()
    assert sorted(found) == list(range(10, 16))


def test_the_sheet_refuses_bad_input(tmp_path, capsys):
    assert cli.main(["tags", "--ids", "587", "--size-mm", "30", "--out", str(tmp_path / "t.png")]) == 3
    assert "id 587 out of range for apriltag_36h11 (ids 0-586)" in capsys.readouterr().err
    assert cli.main(["tags", "--ids", "1", "--size-mm", "30", "--out", str(tmp_path / "t.pdf")]) == 3
    assert "--out must name a .png file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main(["tags", "--ids", "a,b", "--size-mm", "30", "--out", str(tmp_path / "t.png")])
    assert exc.value.code == 2
