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


def test_solve_keys_replace_the_presets_values(tmp_path):
    """Every [solve] threshold and model-term switch reaches the solver's options; a scene
    without them gets the preset's documented defaults; the keys survive a round trip."""
    from photoforce import solve

    text = GOOD.replace("[walls]", "[solve]\nmisfit = 0.1\nmisfit_max = 0.3\n"
                        "rescue_rounds = 1\nmax_saturated = 0.4\nresidual = \"off\"\n"
                        "illumination = \"on\"\ngamma = 2.2\n\n[walls]")
    scene = load_scene(write(tmp_path, text))
    opts = solve.solve_options(scene)
    assert (opts.misfit, opts.misfit_max, opts.rescue_rounds, opts.max_saturated) == (
        0.1, 0.3, 1, 0.4)
    assert (opts.residual, opts.illumination, opts.gamma) == ("off", "on", 2.2)
    assert solve.solve_options(load_scene(write(tmp_path, GOOD))) == solve.solve_options(
        "balanced")
    assert load_scene(write(tmp_path, scene.to_toml())) == scene


@pytest.mark.parametrize("polariscope", ["dark", "bright", "plane-dark", "plane-bright"])
def test_every_polariscope_loads(tmp_path, polariscope):
    text = GOOD.replace("friction = 0.5", f"friction = 0.5\npolariscope = \"{polariscope}\"")
    assert load_scene(write(tmp_path, text)).polariscope == polariscope


@pytest.mark.parametrize("line, message", [
    ("misfit = 0", r"solve\.misfit must be in \[1e-06, 1\]"),
    ("misfit_noise = 0.5", r"solve\.misfit_noise must be >= 1"),
    ("rescue_rounds = 1.5", r"solve\.rescue_rounds must be int"),
    ('residual = "maybe"', r"solve\.residual must be one of auto, on, off"),
    ("gamma = -2.2", r"solve\.gamma must be > 0"),
    ("gamma = 40.0", r"solve\.gamma must be <= 10"),
    ("misfit_floor = 0.3\nmisfit_max = 0.2", r"solve\.misfit_floor must be <= misfit_max"),
    ("misfti = 0.1", r"solve\.misfti is not a known key"),
])
def test_bad_solve_keys_name_the_file_and_key(tmp_path, line, message):
    path = write(tmp_path, GOOD.replace("[walls]", f"[solve]\n{line}\n\n[walls]"))
    with pytest.raises(ConfigError, match=message) as err:
        load_scene(path)
    assert "\n" not in str(err.value)


def test_every_solver_setting_is_a_scene_key_with_its_default_documented():
    """Each field of SolveOptions (but the start's fringe range, a pair, and radius_range,
    which is ``radius_fit_px``) is a [solve] key, shown in the config module's example
    with the balanced preset's default value."""
    import dataclasses
    import re
    import tomllib

    from photoforce import config, solve

    example = config.__doc__.split("[solve]", 1)[1].split("\n\n", 1)[0]
    shown = tomllib.loads("\n".join(re.sub(r"#.*", "", line).strip()
                                    for line in example.splitlines()))
    defaults = solve.solve_options("balanced")
    for f in dataclasses.fields(solve.SolveOptions):
        if f.name in ("start_fringes", "radius_range"):
            continue
        assert f.name in config.SOLVE_NUMBERS or f.name in config.SOLVE_TERMS or (
            f.name == "gamma"), f.name
        assert f.name in shown, f"{f.name} is not in the config module's example"
        if f.name != "gamma":  # the example shows a known γ; the default is None (fitted)
            assert shown[f.name] == getattr(defaults, f.name), f.name
