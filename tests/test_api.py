"""The Python API a notebook uses: the README's example, inputs in memory, progress."""

import io as text_io
import os
import re
from pathlib import Path

import numpy as np
import pytest

import photoforce as pf
from photoforce import truth
from photoforce.io import FrameError, read_image
from photoforce.progress import RunProgress

ROOT = Path(__file__).resolve().parents[1]
FIRST = ROOT / "sample_data" / "biax_0001.png"


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    found = re.search(r"<!-- notebook-example[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert found, "README lost its notebook example"
    return found.group(1)


@pytest.fixture(scope="module")
def notebook():
    """The README's notebook example, run as written from the repository root."""
    here = os.getcwd()
    os.chdir(ROOT)
    try:
        names: dict = {}
        exec(compile(_readme_example(), "README.md notebook example", "exec"), names)
    finally:
        os.chdir(here)
    return names


def test_readme_example_gives_the_true_frame_stress(notebook):
    result, whole = notebook["result"], notebook["whole"]
    true_grains, true_contacts = truth.read_truth(FIRST, "biax_0001")
    _, true_frame = pf.measured_stress(true_grains, true_contacts)
    assert result.summary()["gamma"] == pytest.approx(true_frame["gamma"].iloc[0], rel=5e-3)
    # the stage-by-stage path is the same computation
    assert whole["gamma"].iloc[0] == pytest.approx(result.stress["gamma"].iloc[0], rel=1e-9)
    assert set(result.stage_seconds) == {"read", "detect", "contacts", "solve", "stress"}


def test_fit_images_reproduce_the_solver_residual(notebook):
    result, fit = notebook["result"], notebook["fit"]
    grains = result.grains.set_index("id")
    shown = int(result.grains.loc[result.grains["solved"], "id"].iloc[0])
    assert fit.observed.shape == fit.model.shape == fit.residual.shape
    inside = np.isfinite(fit.observed)
    assert np.isfinite(fit.model[inside]).all()
    # the solver's residual is over its sampled pixels (contact discs left out):
    # the same forward model over the whole disk is within a factor 1.5 of it
    assert fit.rms == pytest.approx(grains.loc[shown, "residual"], rel=0.5)
    # a wrong force would not: a doubled load leaves a residual several times larger
    contacts = result.contacts.copy()
    own = contacts["i"] == shown
    contacts.loc[own, ["f_n_fit", "f_t_fit"]] *= 2.0
    wrong = pf.fit_images(result.frame.fringe, result.grains, contacts, result.scene, shown)
    assert wrong.rms > 3 * fit.rms
    # grains without a fit get NaN model images, never zeros
    rattler = int(result.grains.loc[result.grains["flag"] == "no_contacts", "id"].iloc[0])
    assert np.isnan(result.fit_images(rattler).model).all()
    with pytest.raises(KeyError, match="grain 99999"):
        result.fit_images(99999)


def test_frames_from_arrays_equal_frames_from_files():
    scene = pf.load_scene(ROOT / "sample_data" / "scene.toml")
    from_file = pf.load_frame(FIRST, scene)
    rgb = read_image(FIRST)
    from_rgb = pf.load_frame(rgb, scene, name="x")
    assert np.array_equal(from_rgb.fringe, from_file.fringe)
    assert np.array_equal(from_rgb.particle, from_file.particle)
    pair = pf.load_frame((from_file.fringe, from_file.particle), scene)
    assert np.array_equal(pair.fringe, from_file.fringe) and pair.bit_depth == 16
    with pytest.raises(FrameError, match="in \\[0, 1\\]"):
        pf.load_frame((from_file.fringe * 300, from_file.particle), scene)
    with pytest.raises(FrameError, match="one shape"):
        pf.load_frame((from_file.fringe, from_file.particle[:10]), scene)


def test_progress_prints_plain_lines_off_a_terminal():
    stream = text_io.StringIO()
    with RunProgress(2, stream=stream) as progress:
        assert progress.grains("a") is None  # no bars off a terminal
        progress.frame_done({"frame": "a", "status": "ok", "message": "", "n_grains": 3,
                             "n_contacts": 4, "seconds": 1.25})
        progress.frame_done({"frame": "b", "status": "error", "message": "b.png: truncated"})
    lines = stream.getvalue().splitlines()
    assert lines == ["[1/2] a: ok, 3 grains, 4 contacts, 1.2 s", "[2/2] b: error, b.png: truncated"]


def test_progress_draws_bars_on_a_terminal():
    class Terminal(text_io.StringIO):
        def isatty(self):
            return True

    stream = Terminal()
    with RunProgress(1, stream=stream) as progress:
        update = progress.grains("frame_1")
        for done in (1, 2, 3):
            update(done, 3)
        progress.frame_done({"frame": "frame_1", "status": "ok", "message": ""})
    shown = stream.getvalue()
    assert "frame_1" in shown and "grain" in shown and "1/1" in shown
