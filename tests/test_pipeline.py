"""End to end: a synthetic biax folder with known forces through `photoforce run`."""

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree
from small_scene import SCENE, small_walled_frames

from photoforce.pipeline import frame_stages, run_folder
from photoforce.store import read_store
from photoforce.synth import write_frame


@pytest.fixture(scope="module")
def biax(tmp_path_factory):
    """Two good frames and one truncated file; returns (folder, truth tables per frame)."""
    folder = tmp_path_factory.mktemp("biax")
    truth = {}
    for k, frame in zip((1, 2), small_walled_frames((1, 2)), strict=True):
        write_frame(frame, folder, f"run_{k}", SCENE)
        truth[f"run_{k}"] = (frame.grains, frame.contacts)
    (folder / "run_3.png").write_bytes((folder / "run_1.png").read_bytes()[:5000])
    return folder, truth


@pytest.fixture(scope="module")
def reduced(biax, tmp_path_factory):
    folder, truth = biax
    out = tmp_path_factory.mktemp("out")
    summary = run_folder(folder, out, SCENE, strict=True)
    return out, summary, truth


def test_stages_follow_the_scene():
    assert frame_stages(SCENE) == ["read", "walls", "detect", "contacts", "solve", "stress"]
    assert "walls" not in frame_stages(SCENE.replace(walls=False))


def test_bad_frame_is_reported_and_the_others_go_on(reduced):
    out, summary, _ = reduced
    by_frame = summary.set_index("frame")
    assert list(by_frame["status"]) == ["ok", "ok", "error"]
    message = by_frame.loc["run_3", "message"]
    assert "run_3.png" in message and "\n" not in message
    for name in ("run_1", "run_2"):
        assert (out / "frames" / f"{name}.h5").exists()
        assert (out / "tables" / f"{name}_contacts.csv").exists()
    assert (out / "tracks.csv").exists() and (out / "summary.csv").exists()
    assert not list(out.rglob("*.part"))


def test_grains_contacts_and_forces_match_the_truth(reduced):
    out, _, truth = reduced
    tables, meta = read_store(out / "frames" / "run_1.h5")
    grains, contacts = tables["grains"], tables["contacts"]
    true_grains, true_contacts = truth["run_1"]
    assert len(grains) == len(true_grains)
    assert meta["stages"] == frame_stages(SCENE)
    # Match detected grains to true ones by centre.
    dist, idx = cKDTree(true_grains[["x_px", "y_px"]]).query(grains[["x_px", "y_px"]])
    assert np.max(dist) < 0.5
    to_true = dict(zip(grains["id"], true_grains["id"].to_numpy()[idx], strict=True))
    key = [(to_true[i], to_true.get(j, -1), w) for i, j, w in
           contacts[["i", "j", "wall"]].itertuples(index=False)]
    found = contacts.assign(key=key).set_index("key")
    true_key = list(true_contacts[["i", "j", "wall"]].itertuples(index=False, name=None))
    want = true_contacts.assign(key=[(i, j, w if isinstance(w, str) else "")
                                     for i, j, w in true_key]).set_index("key")
    common = found.index.intersection(want.index)
    solved = found.loc[common, "solved"].astype(bool)
    both = common[solved.to_numpy()]
    f_true = np.hypot(want.loc[both, "f_n"], want.loc[both, "f_t"]).to_numpy()
    f_fit = np.hypot(found.loc[both, "f_n"], found.loc[both, "f_t"]).to_numpy()
    strong = f_true > np.median(f_true) * 0.3
    rel = np.abs(f_fit[strong] - f_true[strong]) / f_true[strong]
    assert len(rel) > 20
    assert np.median(rel) < 0.05
    unsolved = contacts[~contacts["solved"].astype(bool)]
    assert unsolved["f_n"].isna().all()  # no made-up numbers


def test_rerun_resumes_without_redoing_frames(biax, reduced):
    folder, _ = biax
    out, first, _ = reduced
    store = out / "frames" / "run_1.h5"
    before = store.stat().st_mtime_ns
    again = run_folder(folder, out, SCENE, strict=True)
    assert store.stat().st_mtime_ns == before
    assert list(again["message"][:2]) == ["resumed: done before"] * 2
    # a resumed frame keeps every number of its summary row, on disk too
    numbers = ["n_grains", "n_contacts", "n_stress", "solved_share", "gamma", "tau", "seconds"]
    on_disk = pd.read_csv(out / "summary.csv")
    for table in (again, on_disk):
        assert np.allclose(table[numbers][:2].to_numpy(float), first[numbers][:2].to_numpy(float))
    tracks = pd.read_csv(out / "tracks.csv")
    # The same packing in both frames: each track joins grains at the same place.
    where = []
    for name in ("run_1", "run_2"):
        grains = read_store(out / "frames" / f"{name}.h5")[0]["grains"]
        ids = tracks[tracks["frame"] == name].set_index("id")["track_id"]
        where.append(grains.assign(track_id=ids.loc[grains["id"]].to_numpy())
                     .set_index("track_id")[["x_px", "y_px"]].sort_index())
    assert (where[0].index == where[1].index).all()
    assert np.max(np.abs(where[0].to_numpy() - where[1].to_numpy())) < 0.5


def test_correlate_a_run_writes_sk_and_numbers(reduced, tmp_path):
    import json

    from photoforce.cli import main

    out, _, _ = reduced
    assert main(["correlate", str(out), "--out", str(tmp_path)]) == 0
    numbers = json.loads((tmp_path / "correlation.json").read_text())
    assert numbers["frames"] == 2 and numbers["z_iso"] == 3.0
    assert 2.0 <= numbers["z"] <= 6.0 and numbers["gamma_per_grain"] > 0
    radial = pd.read_csv(tmp_path / "radial.csv")
    assert {"qD", "s", "sk"} <= set(radial.columns) and np.isfinite(radial["sk"]).all()
    cuts = pd.read_csv(tmp_path / "cuts.csv")
    assert set(cuts["cut"]) == {"qx=0", "qy=0"}


def test_a_bug_in_one_frame_is_recorded_and_raised_only_when_strict(biax, tmp_path, monkeypatch):
    import photoforce.pipeline as pipeline

    folder, _ = biax
    calls = []

    def broken(frame, scene, **kwargs):
        calls.append(frame.name)
        raise KeyError("deliberate")

    monkeypatch.setattr(pipeline, "reduce_frame", broken)
    summary = run_folder(folder, tmp_path / "out", SCENE).set_index("frame")
    assert calls == ["run_1", "run_2"]  # the batch went on after the first failure
    message = summary.loc["run_1", "message"]
    assert "run_1.png" in message and "internal error" in message and "KeyError" in message
    assert "truncated" in summary.loc["run_3", "message"]  # input errors stay what they are
    with pytest.raises(KeyError, match="deliberate"):
        run_folder(folder, tmp_path / "strict", SCENE, strict=True)
