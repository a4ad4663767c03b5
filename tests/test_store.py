"""HDF5 frame stores: round trip, atomic write, clear error on a bad file."""

import numpy as np
import pandas as pd
import pytest

from photoforce.store import read_store, write_store


def test_round_trip_keeps_columns_types_and_metadata(tmp_path):
    grains = pd.DataFrame(
        {"id": [3, 1], "x": [0.1, 0.2], "size_class": ["small", "large"], "edge": [True, False]}
    )
    contacts = pd.DataFrame({"i": [3], "wall": [""], "f_n": [np.nan]})
    path = write_store(
        tmp_path / "f.h5",
        {"grains": grains, "contacts": contacts},
        {"scene_toml": "[scene]\n", "stages": ["detect", "solve"]},
    )
    tables, meta = read_store(path)
    pd.testing.assert_frame_equal(tables["grains"], grains, check_dtype=False)
    assert tables["grains"]["edge"].dtype == bool and tables["grains"]["id"].dtype.kind == "i"
    assert np.isnan(tables["contacts"]["f_n"][0]) and tables["contacts"]["wall"][0] == ""
    assert meta["scene_toml"] == "[scene]\n" and meta["stages"] == ["detect", "solve"]
    assert "photoforce_version" in meta
    assert not list(tmp_path.glob("*.part"))


def test_unreadable_store_names_the_file(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match="bad.h5: not a readable photoforce store"):
        read_store(bad)


def test_store_gets_ordinary_permissions(tmp_path):
    import os

    umask = os.umask(0o022)
    try:
        path = write_store(tmp_path / "f.h5", {"t": pd.DataFrame({"a": [1]})})
    finally:
        os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644
