"""Fuzzing the readers of user files: a one-line error of the documented kind, or a value.

Never a traceback of another kind, never a hang. Hypothesis draws scene documents
(right keys with wrong values and wrong keys), byte strings behind real image
signatures, and PeGS text files.
"""

import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from photoforce import io, pegs_format
from photoforce.config import (
    ConfigError,
    Scene,
    SizeClass,
    dumps_toml,
    load_scene,
    scene_from_dict,
)
from photoforce.tables import TableError

FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
BASE = Scene(meters_per_pixel=1e-4, fringe_value=200.0,
             size_classes=(SizeClass("small", 20.0),)).to_dict()

values = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.lists(st.floats(allow_nan=True), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


def _one_line(exc):
    text = str(exc)
    assert text and "\n" not in text, repr(text)


@FUZZ
@given(table=st.sampled_from(sorted(BASE) + ["walls", "bogus"]),
       key=st.one_of(st.sampled_from(sorted({k for t in BASE.values() if isinstance(t, dict)
                                               for k in t})), st.text(max_size=8)),
       value=values)
def test_scene_documents(table, key, value):
    doc = {name: (dict(part) if isinstance(part, dict) else [dict(c) for c in part])
           for name, part in BASE.items()}
    if value is None:
        doc.get(table, {}).pop(key, None) if isinstance(doc.get(table), dict) else None
    elif table == "size_classes":
        doc["size_classes"][0][key] = value
    else:
        doc.setdefault(table, {})[key] = value
    try:
        scene = scene_from_dict(doc, source="fuzz.toml")
    except ConfigError as exc:
        _one_line(exc)
        assert "fuzz.toml" in str(exc)
        return
    # accepted: every number finite, and the scene writes TOML that reads back the same
    assert np.isfinite([scene.meters_per_pixel, scene.fringe_value, scene.friction,
                        scene.blur_px, scene.radius_fit_px, *scene.radii_px]).all()
    again = scene_from_dict(tomllib.loads(scene.to_toml()), source="again")
    assert again.to_toml() == scene.to_toml()


@FUZZ
@given(data=st.one_of(st.text(max_size=200).map(str.encode), st.binary(max_size=200)))
def test_scene_files_of_any_bytes(tmp_path, data):
    path = tmp_path / "scene.toml"
    path.write_bytes(b"[scene]\n" + data)
    with pytest.raises(ConfigError) as err:
        load_scene(path)
    _one_line(err.value)


def test_a_scene_path_that_is_a_folder(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        load_scene(tmp_path)


SIGNATURES = [b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b"\xff\xd8\xff"]


@FUZZ
@given(head=st.sampled_from(SIGNATURES + [b""]), body=st.binary(max_size=400),
       cut=st.integers(min_value=0, max_value=2000))
def test_image_bytes(tmp_path, head, body, cut):
    good = (io.encode_image(np.full((12, 9, 3), 77, np.uint8), ".png") if cut % 2
            else io.encode_image(np.full((12, 9), 9, np.uint16), ".tif"))
    for data in (head + body, good[: cut % len(good)] + body):
        path = tmp_path / "frame.png"
        path.write_bytes(data)
        try:
            image = io.read_image(path)
        except io.FrameError as exc:
            _one_line(exc)
            assert "frame.png" in str(exc)
        else:
            assert image.dtype in (np.uint8, np.uint16) and image.ndim in (2, 3)


cells = st.one_of(st.integers(min_value=-(2**66), max_value=2**66),
                  st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.sampled_from(["", "x", "1e300", "-1", "nan", "0"]))


@FUZZ
@given(positions=st.lists(st.lists(cells, min_size=0, max_size=7), max_size=6),
       adjacency=st.lists(st.lists(cells, min_size=0, max_size=6), max_size=6))
def test_pegs_files(tmp_path, positions, adjacency):
    (tmp_path / "particle_positions.txt").write_text(
        "\n".join(",".join(str(c) for c in row) for row in positions))
    (tmp_path / "Adjacency_list.txt").write_text(
        "\n".join(",".join(str(c) for c in row) for row in adjacency))
    try:
        grains, contacts = pegs_format.read_pegs(
            *pegs_format.find_pegs_files(tmp_path), meters_per_pixel=1e-4)
    except TableError as exc:
        _one_line(exc)
        return
    assert np.isfinite(grains[["x", "y", "r"]].to_numpy(float)).all()
    assert (grains["r"] > 0).all() and (grains["id"] >= 0).all()
    assert np.isfinite(contacts[["f_n", "f_t", "beta"]].to_numpy(float)).all()


def test_a_scene_document_round_trip_is_exact():
    assert scene_from_dict(tomllib.loads(dumps_toml(BASE))).to_dict() == BASE
