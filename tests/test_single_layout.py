"""One image for disks and fringes (``layout = "single"``), the ``[detect]`` table, padding."""

import numpy as np
import pytest
from test_detect import match, packed_scene

from photoforce.camera import Camera
from photoforce.config import ConfigError, DetectOptions, scene_from_dict
from photoforce.detect import detect_disks, detect_frame
from photoforce.io import iter_frames, write_image
from photoforce.mismatch import Effects, render_mismatch

DOC = {"scene": {"meters_per_pixel": 1e-4}, "material": {"fringe_value": 200.0},
       "size_classes": [{"name": "disk", "radius_px": 20.0}]}


def test_single_layout_and_detect_table_in_the_scene_file():
    doc = {**DOC, "images": {"layout": "single", "channel": "blue"},
           "detect": {"edge_sigma": 4.0, "contact_share": 0.6}}
    scene = scene_from_dict(doc, "s.toml")
    assert scene.layout == "single" and scene.channel == "blue"
    assert scene.detect == DetectOptions(edge_sigma=4.0, contact_share=0.6)
    assert scene_from_dict(DOC).detect == DetectOptions()  # every key has a default
    again = scene_from_dict(__import__("tomllib").loads(scene.to_toml()), "s.toml")
    assert again == scene
    for table, message in (({"contact_shares": 0.5}, r"detect\.contact_shares is not a known"),
                           ({"contact_share": 1.5}, r"detect\.contact_share must be <= 1"),
                           ({"edge_sigma": 0}, r"detect\.edge_sigma must be > 0"),
                           ({"tolerance": "x"}, r"detect\.tolerance must be float")):
        with pytest.raises(ConfigError, match=message):
            scene_from_dict({**DOC, "detect": table}, "s.toml")
    with pytest.raises(ConfigError, match=r"images\.channel must be one of red, green, blue"):
        scene_from_dict({**DOC, "images": {"layout": "single", "channel": "grey"}}, "s.toml")


def test_single_layout_reads_grey_and_colour_photos_of_any_size(tmp_path):
    rng = np.random.default_rng(0)
    colour = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    grey = rng.integers(0, 65535, (50, 20), dtype=np.uint16)
    write_image(tmp_path / "a_1.png", colour)
    write_image(tmp_path / "a_2.tif", grey)
    write_image(tmp_path / "a_3.png", np.repeat(grey[..., None] // 257, 3, axis=2).astype(
        np.uint8))  # grey stored as RGB
    scene = scene_from_dict({**DOC, "images": {"layout": "single", "channel": "green"}})
    frames = [frame for _, frame in iter_frames(tmp_path, scene)]
    assert [f.shape for f in frames] == [(30, 40), (50, 20), (50, 20)]  # each its own size
    assert all(f.particle is f.fringe for f in frames)
    assert np.array_equal(frames[0].fringe, colour[..., 1] / 255.0)
    assert np.array_equal(frames[1].fringe, grey / 65535.0) and frames[1].bit_depth == 16
    assert np.array_equal(frames[2].fringe, (grey // 257) / 255.0)
    same = scene.replace(same_size=True)  # a time series: the odd size is an error
    errors = [str(f) for _, f in iter_frames(tmp_path, same) if isinstance(f, Exception)]
    assert len(errors) == 1 and "a_1.png: size 40x30 differs" in errors[0]


@pytest.mark.parametrize("polariscope", ["dark", "bright"])
def test_disks_found_in_the_fringe_image_alone(polariscope):
    """A packing rendered by the mismatch renderer with light leaking through the crossed
    polarizers (the disks glow at 0.2 in dark field; a bright field lights the gaps and the
    disks are darker than them): every disk is found from the one image, to 0.1 px."""
    scene, frame = packed_scene()
    truth = frame.grains[(frame.grains.x_px < 330) & (frame.grains.y_px < 330)]  # a corner
    ids = set(truth.id)
    light = frame.contacts[frame.contacts.i.isin(ids) & frame.contacts.j.isin(ids | {-1})]
    light = light.assign(f_n=0.1 * light.f_n, f_t=0.1 * light.f_t)  # up to about a fringe
    single = scene.replace(layout="single", polariscope=polariscope)
    image = render_mismatch(truth, light, single, (360, 360), Effects(leak=0.2),
                            camera=Camera(), seed=2).fringe
    found = detect_disks(image, single)
    hit, k = match(found, truth)
    assert hit.all() and len(found) == len(truth) == len(set(k)) > 40
    err = np.hypot(found.x_px - truth.x_px.to_numpy()[k], found.y_px - truth.y_px.to_numpy()[k])
    assert np.median(err) < 0.1 and err.max() < 2.0  # fringes at the rim pull a few
    assert (found.size_class.to_numpy() == truth.size_class.to_numpy()[k]).all()


def test_padding_is_no_data():
    """A frame padded with pure black rows and columns gives its crop's disks and walls,
    shifted, and the crop's edge flags (the border that cuts is the content's)."""
    scene, frame = packed_scene()
    crop = frame.particle[:, 150:]  # disks cut by the left border
    padded = np.pad(crop, ((20, 7), (11, 30)))
    a, walls_a = detect_frame(crop, scene)
    b, walls_b = detect_frame(padded, scene)
    assert b.attrs["content_px"] == (20, 20 + crop.shape[0], 11, 11 + crop.shape[1])
    assert len(a) == len(b) and (a.edge == b.edge).all() and a.edge.any()
    assert np.allclose(b.x_px - 11, a.x_px) and np.allclose(b.y_px - 20, a.y_px)
    assert np.allclose(b.r_px, a.r_px)
    assert {n: v - (11 if n in ("left", "right") else 20) for n, v in walls_b.items()} == \
        pytest.approx(walls_a)
