"""Calibration with a diametral load: the fringe value of a synthetic series comes back."""

import json

import numpy as np
import pandas as pd
import pytest

from photoforce.camera import Camera
from photoforce.cli import main
from photoforce.config import Scene, SizeClass
from photoforce.synth import render_frame, write_frame

TRUE_FRINGE_VALUE = 150.0  # N/m: what the disk really has
NOMINAL = Scene(meters_per_pixel=1e-4, fringe_value=200.0, walls=False, blur_px=0.7,
                size_classes=(SizeClass("disk", 40.0),))


@pytest.fixture(scope="module")
def series(tmp_path_factory):
    folder = tmp_path_factory.mktemp("calibration")
    grains = pd.DataFrame({"id": [0], "x": [60e-4], "y": [60e-4], "r": [40e-4]})
    loads = [0.4, 0.8, 1.2, 1.6]  # N: 0.5–2.2 fringes at the true fringe value
    for k, load in enumerate(loads):
        contacts = pd.DataFrame({"contact_id": [0, 1], "i": [0, 0], "j": [-1, -1],
                                 "wall": ["bottom", "top"], "beta": [np.pi / 2, -np.pi / 2],
                                 "f_n": [load, load], "f_t": [0.0, 0.0]})
        truth_scene = NOMINAL.replace(fringe_value=TRUE_FRINGE_VALUE)
        frame = render_frame(grains, contacts, truth_scene, (120, 120), Camera(), seed=k)
        write_frame(frame, folder, f"cal_{k}", NOMINAL)
    pd.DataFrame({"file": [f"cal_{k}.png" for k in range(4)], "load_N": loads}).to_csv(
        folder / "loads.csv", index=False)
    (folder / "scene.toml").write_text(NOMINAL.to_toml())
    return folder


def test_calibrate_recovers_the_fringe_value(series, tmp_path, capsys):
    assert main(["calibrate", str(series), "--out", str(tmp_path)]) == 0
    numbers = json.loads((tmp_path / "calibration.json").read_text())
    assert numbers["used"] == 4
    assert numbers["fringe_value"] == pytest.approx(TRUE_FRINGE_VALUE, rel=0.01)
    assert numbers["r2"] > 0.999 and numbers["scatter"] < 0.01
    table = pd.read_csv(tmp_path / "calibration.csv")
    assert np.allclose(table["ratio"], NOMINAL.fringe_value / TRUE_FRINGE_VALUE, rtol=0.01)
    assert "fringe value" in capsys.readouterr().out


def test_calibrate_errors_are_one_line(series, tmp_path, capsys):
    (tmp_path / "loads.csv").write_text("file,load_N\ncal_0.png,-3\ncal_1.png,1\n")
    code = main(["calibrate", str(series), "--loads", str(tmp_path / "loads.csv"),
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "positive" in err and "\n" not in err
