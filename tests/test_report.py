"""The QC report (photoforce.report): one self-contained HTML file for a run output.

One small synthetic run (30 disks, walled, frictional; truth beside the image) is
made once for the module through the command line, which writes the report with the
preset table; the other tests work on copies of that output.
"""

import re
import shutil
import sys

import numpy as np
import pandas as pd
import pytest
from browser import inspect_page, require_browser

import photoforce.report
from photoforce.camera import Camera
from photoforce.cli import main
from photoforce.config import PRESETS, Scene, SizeClass
from photoforce.io import write_csv
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.quality import own_imbalance
from photoforce.report import quality, write_report
from photoforce.store import read_store, write_store
from photoforce.synth import render_frame, write_frame

SCENE = Scene(name="report-test", meters_per_pixel=1.0e-4, fringe_value=200.0, friction=0.5,
              walls=True, blur_px=0.7,
              size_classes=(SizeClass("small", 30.0), SizeClass("large", 36.0)))
CAMERA = Camera(background=0.04, gain=0.9, blur_px=0.7, photons=4000.0, read_noise=0.002)
FRAME = "frame_0001"
HOSTILE = "<script>alert('x')&<b>bold$_$"
"""A frame name (and file name) that breaks a page which does not escape it (and mathtext)."""


@pytest.fixture(scope="module")
def run_output(tmp_path_factory):
    """(images folder, run output folder) of `photoforce run` on one synthetic frame."""
    root = tmp_path_factory.mktemp("report")
    packing = jammed_packing(30, 1e-3, size_ratio=1.2, large_fraction=0.2, friction=0.5,
                             walls=True, seed=7)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=30.0,
                                              meters_per_pixel=SCENE.meters_per_pixel,
                                              fringe_value=SCENE.fringe_value, mean_fringes=1.5)
    grains["size_class"] = grains["size_class"].astype(str)
    frame = render_frame(grains, contacts, SCENE, (info["height_px"], info["width_px"]), CAMERA,
                         seed=1, walls_px=info["walls_px"])
    images, out = root / "images", root / "out"
    write_frame(frame, images, FRAME, SCENE)
    (images / "scene.toml").write_text(SCENE.to_toml())
    assert main(["run", str(images), "--out", str(out), "--executor", "serial", "-q"]) == 0
    return images, out


def _html(out):
    return (out / "report.html").read_text(encoding="utf-8")


def _copy(out, tmp_path):
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "report.html").unlink()
    return copy


def test_quality_numbers_on_hand_made_tables():
    """Imbalance of a grain's own fit, f_n/<f_n> once per contact, contact flags grouped."""
    contacts = pd.DataFrame({
        "contact_id": [0, 1, 0, 1, 2, 2], "i": [1, 1, 2, 3, 4, 5], "j": [2, 3, 1, 1, 5, 4],
        "beta": [0.0, np.pi, np.pi, 0.0, 0.0, np.pi], "valid": [True] * 4 + [False] * 2,
        "solved": [True] * 4 + [False] * 2, "f_n": [1.0, 3.0, 1.0, 3.0, np.nan, np.nan],
        "f_n_fit": [2.0, 1.0, 1.0] + [np.nan] * 3, "f_t_fit": [0.0, 0.0, 0.0] + [np.nan] * 3,
        "flag": ["", "", "", "", "grain 4: x; grain 5: y", "grain 5: y; grain 4: x"]})
    imbalance = own_imbalance(pd.DataFrame({"id": [1, 2, 3, 4, 5]}), contacts)
    # grain 1: loads 2 and 1 from opposite sides, |Σ f| / Σ f_n = 1/3; grains 2, 3: one each
    assert imbalance["id"].tolist() == [1]
    assert imbalance["net_force"].iloc[0] == pytest.approx(1 / 3)
    assert sorted(quality.force_ratios(contacts)) == [0.5, 1.5]
    groups = quality.contact_flag_groups(contacts)
    assert groups.to_dict("records") == [{"reason": "grain: x; grain: y", "contacts": 1,
                                          "valid": False}]


def test_report_is_one_self_contained_page(run_output):
    _, out = run_output
    html = _html(out)
    assert html.count('<section id="frame-') == 1
    assert f"Frame {FRAME}" in html
    sources = re.findall(r'\bsrc="([^"]*)"', html)
    assert len(sources) == html.count("<img ") >= 6  # overview, network, 2 fit, dist., truth
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert all(h.startswith("#") for h in re.findall(r'\bhref="([^"]*)"', html))
    assert "<script" not in html.lower() and "<link" not in html.lower()
    assert "photoforce.contacts.background_noise" in html  # what the noise estimate is
    assert "[scene]" in html and 'name = &quot;report-test&quot;' in html


def test_report_flags_truth_and_preset_tables(run_output):
    _, out = run_output
    html = _html(out)
    assert "Grains per flag" in html and '<td class="text">(none)</td>' in html
    assert "median error" in html
    presets = pd.read_csv(out / "presets.csv", keep_default_na=False)
    assert presets["preset"].tolist() == list(PRESETS)
    assert set(presets["frame"]) == {FRAME}
    for preset in PRESETS:
        assert f'<td class="text">{preset}</td>' in html
    done = presets[presets["problem"] == ""]
    assert len(done) >= 2
    assert (pd.to_numeric(done["seconds"]) > 0).all()
    assert (pd.to_numeric(done["solved_share"]) > 0.9).all()


def test_report_escapes_names_messages_and_missing_photographs(run_output, tmp_path):
    """A frame named HOSTILE whose photograph (also named HOSTILE) is gone, and an error row."""
    _, out = run_output
    copy = _copy(out, tmp_path)
    tables, meta = read_store(copy / "frames" / f"{FRAME}.h5")
    meta["source"] = [str(tmp_path / f"{HOSTILE}.png")]
    tables["grains"].loc[0, "flag"] = "odd<i>&flag"
    write_store(copy / "frames" / f"{HOSTILE}.h5", tables, meta)
    summary = pd.read_csv(copy / "summary.csv", keep_default_na=False)
    error = pd.DataFrame({"frame": [f"{HOSTILE}2"], "status": ["error"],
                          "message": [f"{HOSTILE}.png: truncated <file> & more"]})
    write_csv(copy / "summary.csv",
              pd.concat([summary.assign(frame=HOSTILE), error], ignore_index=True))
    html = write_report(copy, presets=False).read_text("utf-8")
    assert "<script" not in html.lower() and "<b>bold" not in html
    escaped = "&lt;script&gt;alert(&#x27;x&#x27;)&amp;&lt;b&gt;bold$_$"
    assert f"Frame {escaped}" in html
    assert "truncated &lt;file&gt; &amp; more" in html
    assert '<td class="text">odd&lt;i&gt;&amp;flag</td>' in html
    assert html.count('<section id="frame-') == 1
    assert "Photographs not found" in html and "Fit images left out" in html
    assert "Skipped (<code>--no-presets</code>)" in html


def test_report_without_matplotlib_says_which_figures_it_left_out(run_output, tmp_path,
                                                                  monkeypatch):
    _, out = run_output
    copy = _copy(out, tmp_path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    html = write_report(copy, presets=False).read_text("utf-8")
    assert "<img" not in html
    assert "figure(s) left out" in html and "matplotlib is not installed" in html
    assert f"{FRAME}: force network" in html and "Figure left out" in html
    assert "Grains per flag" in html and "median error" in html


def test_report_opens_in_a_real_browser(run_output, tmp_path):
    require_browser()
    _, out = run_output
    html = _html(out)
    page = inspect_page(out / "report.html", tmp_path / "report.png")
    assert page.broken_images == []
    assert len(page.images) >= html.count("<img ") > 0
    assert page.console_errors == []
    assert page.title == f"photoforce report: {SCENE.name}"
    assert page.screenshot.stat().st_size > 10_000


def test_cli_report_and_run_without_report(run_output, tmp_path, capsys, monkeypatch):
    images, out = run_output
    copy = _copy(out, tmp_path)
    assert main(["report", str(copy), "--no-presets"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {copy / 'report.html'}"
    (copy / "report.html").unlink()
    # the frame is resumed: no solve; --no-report writes no report
    assert main(["run", str(images), "--out", str(copy), "--executor", "serial", "-q",
                 "--no-report"]) == 0
    assert not (copy / "report.html").exists()
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "no summary.csv" in capsys.readouterr().err
    # a report that fails is one line on stderr and keeps the run's exit status
    def broken(out_dir, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(photoforce.report, "write_report", broken)
    capsys.readouterr()
    assert main(["run", str(images), "--out", str(copy), "--executor", "serial", "-q"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"photoforce run: report {copy / 'report.html'} not written: "
                       "RuntimeError: disk on fire")
