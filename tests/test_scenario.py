"""Scenario TOML loading: shipped scenarios, relative textures, and clear errors on bad input."""
from pathlib import Path

import numpy as np
import pytest

from mav_ssl.camera import CameraModel, Plane
from mav_ssl.sim import Box, Cylinder, Renderer, list_scenarios, load_scenario

TEX_DIR = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"
MINE = ("flat_grass", "obstacle_field", "obstacle_field_e2", "sloped_gravel", "hover_pads")

MINIMAL = """
name = "tiny"
description = "one box"

[ground]
texture = "tex/ground.png"
scale_m_px = 0.01

[[obstacles]]
type = "box"
north_m = 1.0
east_m = 2.0
size_m = [1.0, 2.0]
height_m = 1.5
texture = "tex/ground.png"
scale_m_px = 0.005
"""


@pytest.fixture
def tiny_dir(tmp_path):
    import cv2

    (tmp_path / "tex").mkdir()
    cv2.imwrite(str(tmp_path / "tex" / "ground.png"), np.full((64, 64), 120, np.uint8))
    return tmp_path


def write(dir_: Path, text: str, name="s.toml") -> Path:
    p = dir_ / name
    p.write_text(text)
    return p


def test_shipped_scenarios_load_and_render():
    names = list_scenarios()
    assert set(MINE) <= set(names)
    cam = CameraModel.default()
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name  # the file's name key matches its file name
        assert sc.description
        assert sc.source_path is not None and sc.source_path.name == f"{name}.toml"
        for tex in [sc.ground.texture, *[o.texture for o in sc.obstacles], *[p.texture for p in sc.patches]]:
            assert tex.is_file()
        # one frame from 5 m above the origin's ground renders without error
        h0 = float(sc.ground_plane.altitude_at(0.0, 0.0))
        res = Renderer(sc, cam, rng=0).render_pose(np.array([0.0, 0.0, -(h0 + 5.0)]), np.eye(3))
        assert res.image.shape == (240, 320, 3) and res.image.std() > 1.0


def test_shipped_obstacle_fields_span_the_height_range():
    for name in ("obstacle_field", "obstacle_field_e2"):
        sc = load_scenario(name)
        heights = np.array([o.height_m for o in sc.obstacles])
        assert heights.min() <= 0.3 + 1e-9 and heights.max() >= 4.0 - 1e-9
        assert any(isinstance(o, Box) for o in sc.obstacles) and any(isinstance(o, Cylinder) for o in sc.obstacles)
    # E2 is visually different from E1: other ground, mostly other obstacle textures
    e1, e2 = load_scenario("obstacle_field"), load_scenario("obstacle_field_e2")
    assert e1.ground.texture != e2.ground.texture
    t1, t2 = {o.texture.name for o in e1.obstacles}, {o.texture.name for o in e2.obstacles}
    assert len(t2 - t1) >= 2


def test_sloped_scenario_plane():
    sc = load_scenario("sloped_gravel")
    plane = sc.ground_plane
    assert isinstance(plane, Plane)
    assert plane.altitude_at(10.0, 0.0) == pytest.approx(1.5)
    assert plane.altitude_at(0.0, 10.0) == pytest.approx(1.5)
    slope_deg = np.degrees(np.arccos(-plane.normal_ned[2]))
    assert 10.0 <= slope_deg <= 15.0


def test_relative_texture_paths_and_load_by_path(tiny_dir):
    p = write(tiny_dir, MINIMAL)
    for arg in (p, str(p)):
        sc = load_scenario(arg)
        assert sc.ground.texture == (tiny_dir / "tex" / "ground.png").resolve()
        assert sc.source_path == p.resolve()
        (box,) = sc.obstacles
        assert isinstance(box, Box)
        assert (box.north_m, box.east_m, box.size_m, box.height_m) == (1.0, 2.0, (1.0, 2.0), 1.5)
        assert box.base_m == 0.0 and box.yaw_deg == 0.0 and box.tint_bgr == (1.0, 1.0, 1.0)
        assert sc.lighting.noise_std == 1.5  # defaults of the fixed format


@pytest.mark.parametrize(
    "edit, exc, words",
    [
        (lambda t: t.replace("height_m = 1.5", "heigth_m = 1.5"), ValueError, ["heigth_m", "obstacles[0]"]),
        (lambda t: t + '\nfoo = 1\n', ValueError, ["foo"]),
        (lambda t: t.replace("scale_m_px = 0.01", "scale_m_px = 0.01\nslope = 0.1"), ValueError, ["slope", "ground"]),
        (lambda t: t.replace('type = "box"', 'type = "sphere"'), ValueError, ["sphere"]),
        (lambda t: t.replace("height_m = 1.5", 'height_m = "1.5"'), ValueError, ["height_m"]),
        (lambda t: t.replace("height_m = 1.5", "height_m = 1.5\nbase_m = 2.0"), ValueError, ["base_m"]),
        (lambda t: t.replace("size_m = [1.0, 2.0]", "size_m = [1.0]"), ValueError, ["size_m"]),
        (lambda t: t.replace("scale_m_px = 0.01", "scale_m_px = 0.0"), ValueError, ["scale_m_px"]),
        (lambda t: t.replace("scale_m_px = 0.01\n", ""), ValueError, ["scale_m_px", "missing"]),
        (lambda t: t.replace('texture = "tex/ground.png"', 'texture = "tex/nope.png"', 1), FileNotFoundError, ["nope.png"]),
        (lambda t: t + "\n[lighting]\nambient = 1.5\n", ValueError, ["ambient"]),
        (lambda t: t + "\n[lighting]\nsunshine = 1\n", ValueError, ["sunshine", "lighting"]),
        (lambda t: t.replace("[ground]", "[grund]"), ValueError, ["grund"]),
        (lambda t: t.replace("name = ", "name == "), ValueError, ["invalid TOML"]),
    ],
)
def test_malformed_scenarios_name_the_problem(tiny_dir, edit, exc, words):
    p = write(tiny_dir, edit(MINIMAL))
    with pytest.raises(exc) as info:
        load_scenario(p)
    for w in words:
        assert w in str(info.value)


def test_bad_name_lists_available_and_missing_file(tmp_path):
    with pytest.raises(ValueError) as info:
        load_scenario("no_such_world")
    assert "no_such_world" in str(info.value) and "flat_grass" in str(info.value)
    with pytest.raises(FileNotFoundError):
        load_scenario(tmp_path / "absent.toml")


def test_patches_parse(tiny_dir):
    text = MINIMAL + """
[[patches]]
texture = "tex/ground.png"
scale_m_px = 0.01
north_m = [-1.0, 1.0]
east_m = [3.0, 5.0]
"""
    sc = load_scenario(write(tiny_dir, text))
    (patch,) = sc.patches
    assert patch.north_m == (-1.0, 1.0) and patch.east_m == (3.0, 5.0)
    with pytest.raises(ValueError, match="north_m"):
        load_scenario(write(tiny_dir, text.replace("[-1.0, 1.0]", "[1.0, -1.0]"), "bad.toml"))
