"""The product end to end: `run_folder` on the shipped sample_data against its truth.

The headline numbers a user reads — the frame's Σ, Γ, τ/Γ in summary.csv and
the S(q) computed from the run's tables — must equal those of the truth
tables, not only the per-contact forces.
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from photoforce import correlation, stress, truth
from photoforce.config import load_scene
from photoforce.executor import make_executor
from photoforce.pipeline import run_folder
from photoforce.store import read_store

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
FRAMES = ("biax_0001", "biax_0002", "biax_0003")


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample_out")
    with make_executor("processes:2") as executor:
        summary = run_folder(SAMPLE, out, load_scene(SAMPLE / "scene.toml"), executor=executor,
                             strict=True)
    return out, summary.set_index("frame")


def _truth(name):
    return truth.read_truth(SAMPLE / f"{name}.png", name)


@pytest.mark.parametrize("name", FRAMES)
def test_frame_stress_in_the_summary_equals_the_truth(sample_run, name):
    out, summary = sample_run
    true_grains, true_contacts = _truth(name)
    _, true_frame = stress.measured_stress(true_grains, true_contacts)
    true_row = true_frame.iloc[0]
    row = summary.loc[name]
    assert row["status"] == "ok"
    # every grain's stress is measured on this frame: rattlers carry Σ_i = 0
    assert row["n_stress"] == row["n_grains"] == len(true_grains)
    gamma = true_row["gamma"]
    assert row["gamma"] == pytest.approx(gamma, rel=5e-3)
    assert row["tau_over_gamma"] == pytest.approx(true_row["tau_over_gamma"], rel=5e-3)
    frame = read_store(out / "frames" / f"{name}.h5")[0]["frame"].iloc[0]
    for part in ("sxx", "syy", "sxy"):
        assert abs(frame[part] - true_row[part]) <= 5e-3 * gamma, part
    # the truth-free measures agree: both sides of a contact, and each grain's balance
    assert row["two_sided_n"] > 150 and row["two_sided_median"] < 0.01
    assert row["imbalance_median"] < 0.01


@pytest.mark.parametrize("name", FRAMES)
def test_contact_counts_are_of_valid_contacts(sample_run, name):
    out, summary = sample_run
    contacts = pd.read_csv(out / "tables" / f"{name}_contacts.csv")
    valid = contacts[contacts["valid"]]
    pairs = valid["contact_id"].nunique()
    assert summary.loc[name, "n_contacts"] == pairs
    assert summary.loc[name, "n_candidates"] == contacts["contact_id"].nunique() > pairs
    # every true contact above a tenth of the median load is found, solved and right
    compared = truth.compare_forces(read_store(out / "frames" / f"{name}.h5")[0]["grains"],
                                    contacts.fillna({"wall": ""}), *_truth(name))
    loaded = compared[compared["load"] > 0.1]
    assert loaded["solved"].all()
    assert np.median(loaded["error"]) < 0.005 and np.percentile(loaded["error"], 95) < 0.02


def _structure_factors(out, name):
    """S(q) of the run's grain stresses and of the truth's, on one window and grid."""
    tables = read_store(out / "frames" / f"{name}.h5")[0]
    known, used = stress.stress_inputs(tables["grains"], tables["contacts"])
    run = stress.grain_stress(tables["grains"].loc[known, ["id", "x", "y", "r"]], used)
    true_grains, true_contacts = _truth(name)
    true = stress.grain_stress(true_grains[["id", "x", "y", "r"]], true_contacts)
    lo, hi = true[["x", "y"]].min().to_numpy(), true[["x", "y"]].max().to_numpy()
    pad = true["r"].mean()
    window = (lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)
    return (correlation.structure_factor(run, window=window),
            correlation.structure_factor(true, window=window))


@pytest.mark.parametrize("name", FRAMES)
def test_structure_factor_of_the_run_equals_the_truth(sample_run, name):
    out, _ = sample_run
    run, true = _structure_factors(out, name)
    trusted = true.trusted()
    assert trusted.sum() > 100
    # At every trusted q: within 2 % of S_true, or of the mean S where the true
    # spectrum nearly vanishes (there a relative error measures nothing).
    scale = np.maximum(true.s, true.s[trusted].mean())
    assert np.max(np.abs(run.s - true.s)[trusted] / scale[trusted]) < 0.02
    # the angle average a user plots: within 2 % in every q bin
    radial_run, radial_true = correlation.radial_average(run), correlation.radial_average(true)
    assert np.allclose(radial_run["qD"], radial_true["qD"], rtol=1e-3)
    assert np.max(np.abs(radial_run["s"] / radial_true["s"] - 1)) < 0.02
