"""Scene config: loading, validation errors that name file and key, round trip."""

import pytest

from photoforce.config import ConfigError, load_scene, scene_from_dict

GOOD = """
[scene]
name = "biax"
meters_per_pixel = 1.0e-4
friction = 0.5

[material]
fringe_value = 200.0

[images]
layout = "pair"
blur_px = 0.7

[[size_classes]]
name = "small"
radius_px = 30

[[size_classes]]
name = "large"
radius_px = 42.0

[walls]
left = 10.0
"""


def write(tmp_path, text):
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def test_good_scene_loads_with_defaults(tmp_path):
    scene = load_scene(write(tmp_path, GOOD))
    assert scene.meters_per_pixel == 1e-4 and scene.fringe_value == 200.0
    assert scene.radii_px == (30.0, 42.0) and scene.friction == 0.5 and not scene.frictionless
    assert scene.layout == "pair" and scene.polariscope == "dark" and scene.walls
    assert scene.wall_positions_px == {"left": 10.0} and scene.blur_px == 0.7
    assert scene.preset == "balanced" and scene.radius_fit_px == 1.0


def test_round_trip_through_toml(tmp_path):
    scene = load_scene(write(tmp_path, GOOD))
    again = load_scene(write(tmp_path, scene.to_toml()))
    assert again == scene


@pytest.mark.parametrize(
    "edit, message",
    [
        (("meters_per_pixel = 1.0e-4\n", ""), r"scene\.toml: scene\.meters_per_pixel is missing"),
        (
            ("meters_per_pixel = 1.0e-4", "meters_per_pixel = -1.0"),
            r"scene\.meters_per_pixel must be > 0",
        ),
        (("fringe_value = 200.0", 'fringe_value = "x"'), r"material\.fringe_value must be float"),
        (('layout = "pair"', 'layout = "triple"'), r"images\.layout must be one of rgb, pair"),
        (("friction = 0.5", "friction = -0.1"), r"scene\.friction must be >= 0"),
        (("friction = 0.5", "friction = 0.5\nfrictoin = 1"), r"scene\.frictoin is not a known key"),
        (("radius_px = 30\n", "radius_px = 0\n"), r"size_classes\[0\]\.radius_px must be > 0"),
        (("blur_px = 0.7", "blur_px = -1"), r"images\.blur_px must be >= 0"),
        (("left = 10.0", "middle = 3.0"), r"walls\.middle is not a known key"),
        (("[scene]", "[scene]\nperiodic = true\nwalls = true"), r"scene\.walls cannot be true"),
        (("left = 10.0", "left = 10.0\n[solve]\nradius_fit_px = -0.5"),
         r"solve\.radius_fit_px must be >= 0"),
    ],
)
def test_bad_values_name_the_file_and_key(tmp_path, edit, message):
    path = write(tmp_path, GOOD.replace(*edit))
    with pytest.raises(ConfigError, match=message) as err:
        load_scene(path)
    assert "\n" not in str(err.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scene(write(tmp_path, "[scene\n"))
    with pytest.raises(ConfigError, match=r"\[\[size_classes\]\] is missing"):
        scene_from_dict({"scene": {"meters_per_pixel": 1.0}, "material": {"fringe_value": 1.0}})
