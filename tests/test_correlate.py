"""`photoforce correlate` on annular-cell-like PeGS tables: 20 frames × 1800 grains."""

import json
import time

import numpy as np
import pandas as pd
import pytest

from photoforce import known_fields as kf
from photoforce import pegs_format
from photoforce.cli import main

MPP = 1.0e-4  # m/px


@pytest.fixture(scope="module")
def annulus_pegs(tmp_path_factory):
    grains, contacts, info = kf.annulus_tables()  # frames 6 (Γ < 0) and 13 (QC) are bad
    folder = tmp_path_factory.mktemp("annulus_pegs")
    pegs_format.write_pegs(folder, grains.assign(x=grains["x"] * MPP, y=grains["y"] * MPP,
                                                 r=grains["r"] * MPP),
                           contacts, meters_per_pixel=MPP)
    return folder, info


def test_states_of_real_looking_tables_with_error_bars_and_named_exclusions(annulus_pegs,
                                                                            tmp_path, capsys):
    folder, info = annulus_pegs
    start = time.perf_counter()
    code = main(["correlate", str(folder), "--out", str(tmp_path), "--meters-per-pixel",
                 str(MPP), "--friction", "0.5", "--states", "step:5",
                 "--exclude", "nonpositive", "--plot"])
    seconds = time.perf_counter() - start
    out = capsys.readouterr().out
    assert code == 0, out
    print(f"photoforce correlate, 20 × {info['grains']} grains, 4 states with figures: "
          f"{seconds:.1f} s")
    assert "excluded frame 6: total Γ = -" in out and "excluded frame 13: failed QC" in out
    frames = pd.read_csv(tmp_path / "frames.csv").set_index("number")
    assert frames.loc[[6, 13], "status"].tolist() == ["excluded", "excluded"]
    assert (frames.drop(index=[6, 13])["status"] == "used").all()
    assert frames["n_fn_nonpositive"].drop(index=[6, 13]).between(1, 200).all()
    states = pd.read_csv(tmp_path / "states.csv")
    assert states["state"].tolist() == ["frames_1-5", "frames_7-11", "frames_12-17",
                                        "frames_18-20"]
    summary = json.loads((tmp_path / "correlation.json").read_text())
    assert summary["c"] == 2.8 and summary["D"] == pytest.approx(0.8 * info["spacing_px"] * MPP)
    assert {e["frame"] for e in summary["excluded_frames"]} == {"6", "13"}
    for state in states["state"]:
        numbers = json.loads((tmp_path / state / "correlation.json").read_text())
        assert numbers["c"] == 2.8 and numbers["D_definition"].startswith("small grain")
        assert numbers["region"]["kind"] == "annulus" and numbers["geometry"] == "polar"
        fit = numbers["isotropic_fit_at_K_gamma"]
        assert fit["status"] == "ok"  # not collapsed: ξ near the drawn one
        assert 0.85 < fit["xi"] / (info["xi_px"] * MPP) < 1.05
        for name in ("radial", "cuts"):
            table = pd.read_csv(tmp_path / state / f"{name}.csv")
            assert np.isfinite(table["s_err"]).all() and (table["s_err"] > 0).all()
        for png in ("sk_radial", "sk_contours", "sk_cuts", "real_space"):
            assert (tmp_path / state / f"{png}.png").stat().st_size > 10_000
    assert (states["frames"].str.split().str.len() == [5, 5, 5, 3]).all()


def test_one_state_writes_at_the_top_and_bad_inputs_are_one_line(annulus_pegs, tmp_path,
                                                                 capsys):
    folder, _ = annulus_pegs
    assert main(["correlate", str(folder), "--out", str(tmp_path), "--meters-per-pixel",
                 str(MPP), "--friction", "0.5", "--frames", "1:3", "--region", "mask",
                 "--bootstrap", "20"]) == 0
    numbers = json.loads((tmp_path / "correlation.json").read_text())
    assert numbers["frames"] == 3 and numbers["region"]["kind"] == "mask"
    assert numbers["geometry"] == "cartesian"
    frames = pd.read_csv(tmp_path / "frames.csv")
    assert (frames["status"] == "not selected").sum() == 17
    capsys.readouterr()
    for args, message in ((["--friction", "0.5"], "needs --meters-per-pixel and --friction"),
                          (["--meters-per-pixel", "1e-4", "--friction", "0.5", "--states",
                            "gamma"], "states: 'gamma'"),
                          (["--meters-per-pixel", "1e-4", "--friction", "0.5", "--region",
                            "annulus:1,2"], "region: 'annulus:1,2'")):
        assert main(["correlate", str(folder), "--out", str(tmp_path / "x"), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err
    assert main(["correlate", str(tmp_path), "--out", str(tmp_path / "y")]) == 2
    assert "not a photoforce run output" in capsys.readouterr().err
