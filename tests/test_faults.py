"""Faults and hostile input: one-line errors naming the file, and nothing lost or mixed up.

The run-level cases use one small synthetic frame (30 disks), copied as needed.
"""

import errno
import os
import shutil
import sys

import cv2
import h5py
import numpy as np
import pandas as pd
import pytest
from small_scene import SCENE, small_walled_frames

from photoforce import io, outdir
from photoforce.config import ConfigError, dumps_toml, load_scene
from photoforce.errors import InputError, OutputError
from photoforce.pipeline import read_run, run_folder
from photoforce.store import read_store, write_store
from photoforce.synth import write_frame


@pytest.fixture(scope="module")
def one_frame(tmp_path_factory):
    """A folder with one good frame ``f_1.png`` and its scene.toml."""
    folder = tmp_path_factory.mktemp("one")
    (frame,) = small_walled_frames((1,))
    write_frame(frame, folder, "f_1", SCENE)
    (folder / "scene.toml").write_text(SCENE.to_toml())
    return folder


def _copy(folder, tmp_path, *names):
    target = tmp_path / "in"
    target.mkdir()
    for source, name in names:
        shutil.copy(folder / source, target / name)
    return target


# ------------------------------------------------------------------ scene values


@pytest.mark.parametrize("table, key, value, words", [
    ("scene", "friction", "nan", "finite"),
    ("solve", "radius_fit_px", "nan", "finite"),
    ("images", "blur_px", "inf", "finite"),
    ("images", "blur_px", "40.0", "half the smallest radius"),
    ("scene", "friction", "1e9", "friction coefficient"),
    ("scene", "name", '"two\\nlines"', "control characters"),
    ("walls", "left", "-inf", "finite"),
])
def test_non_finite_or_out_of_range_scene_values_are_one_line_errors(tmp_path, table, key,
                                                                     value, words):
    doc = SCENE.to_dict()
    doc.setdefault(table, {})[key] = "@"
    path = tmp_path / "scene.toml"
    path.write_text(dumps_toml(doc).replace('"@"', value))
    with pytest.raises(ConfigError, match=words) as err:
        load_scene(path)
    message = str(err.value)
    assert str(path) in message and f"{table}.{key}" in message and "\n" not in message


def test_an_infinite_radius_is_refused(tmp_path):
    doc = SCENE.to_dict()
    doc["size_classes"][0]["radius_px"] = "@"
    path = tmp_path / "scene.toml"
    path.write_text(dumps_toml(doc).replace('"@"', "inf"))
    with pytest.raises(ConfigError, match="size_classes\\[0\\].radius_px must be a finite"):
        load_scene(path)


def test_any_scene_name_writes_valid_toml(tmp_path):
    import tomllib

    path = tmp_path / "scene.toml"
    plain = SCENE.replace(name='quote " back \\ é [x]')
    path.write_text(plain.to_toml())
    assert load_scene(path).name == plain.name
    odd = SCENE.replace(name="tab\tnew\nline \x7f")  # made in code, not from a file
    assert tomllib.loads(odd.to_toml())["scene"]["name"] == odd.name  # still valid TOML
    path.write_text(odd.to_toml())
    with pytest.raises(ConfigError, match="scene.name must not contain control characters"):
        load_scene(path)


# ------------------------------------------------------------------ file names


def test_two_files_with_one_stem_are_two_frames(one_frame, tmp_path):
    folder = _copy(one_frame, tmp_path, ("f_1.png", "x.png"), ("f_1.png", "y.png"))
    (folder / "x.tif").write_bytes(_tiff_bytes(folder / "x.png"))
    names = [ref.name for ref in io.list_frames(folder, SCENE)]
    assert names == ["x.png", "x.tif", "y"]


def _tiff_bytes(png):
    import cv2

    ok, buffer = cv2.imencode(".tif", cv2.imread(str(png), cv2.IMREAD_UNCHANGED))
    assert ok
    return buffer.tobytes()


def test_two_polarized_images_for_one_pair_name_both(tmp_path):
    pair = SCENE.replace(layout="pair")
    grey = np.zeros((20, 20), np.uint8)
    for name in ("f8_pol.png", "f8_pol.tif", "f8_unpol.png"):
        io.write_image(tmp_path / name, grey)
    (ref,) = io.list_frames(tmp_path, pair)
    with pytest.raises(io.FrameError, match="f8_pol.png and .*f8_pol.tif: 2 polarized"):
        io.read_frame(ref, pair)


@pytest.mark.skipif(sys.platform == "darwin", reason="macOS file names must be UTF-8")
def test_a_non_utf8_file_name_is_processed_and_written(one_frame, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    odd = os.fsdecode(b"frame_\xff.png")
    shutil.copy(one_frame / "f_1.png", folder / odd)
    out = tmp_path / "out"
    summary = run_folder(folder, out, SCENE, strict=True)
    assert list(summary["status"]) == ["ok"]
    name = summary["frame"].iloc[0]
    assert name == "frame_\\xff"  # printable everywhere
    assert pd.read_csv(out / "summary.csv")["frame"].iloc[0] == name
    assert (out / "tables" / f"{name}_grains.csv").exists()


def test_a_frame_without_disks_is_a_frame_error_naming_the_file(one_frame, tmp_path):
    folder = _copy(one_frame, tmp_path, ("f_1.png", "f_1.png"))
    blank = np.zeros_like(cv2.imread(str(folder / "f_1.png")))
    cv2.imwrite(str(folder / "f_2.png"), blank)
    summary = run_folder(folder, tmp_path / "out", SCENE).set_index("frame")
    assert summary.loc["f_1", "status"] == "ok"
    message = summary.loc["f_2", "message"]
    assert summary.loc["f_2", "status"] == "error"
    assert "f_2.png" in message and "no disks" in message and "\n" not in message


def test_complete_images_with_trailing_bytes_are_read(one_frame, tmp_path):
    data = (one_frame / "f_1.png").read_bytes()
    (tmp_path / "a.png").write_bytes(data + b"camera trailer " * 10)
    assert io.read_image(tmp_path / "a.png").shape[2] == 3
    import cv2

    ok, jpeg = cv2.imencode(".jpg", np.full((16, 16, 3), 80, np.uint8))
    (tmp_path / "b.jpg").write_bytes(jpeg.tobytes() + b"\x00junk")
    assert io.read_image(tmp_path / "b.jpg").shape == (16, 16, 3)
    (tmp_path / "c.jpg").write_bytes(jpeg.tobytes()[: len(jpeg) // 2])
    with pytest.raises(io.FrameError, match="c.jpg: truncated JPEG"):
        io.read_image(tmp_path / "c.jpg")


def test_frames_of_other_sizes_are_each_their_own_unless_same_size(one_frame, tmp_path):
    folder = _copy(one_frame, tmp_path, ("f_1.png", "b.png"), ("f_1.png", "c.png"))
    io.write_image(folder / "a.png", np.zeros((40, 50, 3), np.uint8))  # small, sorts first
    sizes = {ref.name: frame for ref, frame in io.iter_frames(folder, SCENE)}
    assert sizes["a"].shape == (40, 50) and sizes["b"].shape == sizes["c"].shape
    strict = {ref.name: frame for ref, frame in io.iter_frames(folder,
                                                                SCENE.replace(same_size=True))}
    assert isinstance(strict["a"], io.FrameError) and "a.png: size 50x40" in str(strict["a"])
    assert not isinstance(strict["b"], io.FrameError)


# ------------------------------------------------------------------ outputs


def test_out_equal_to_the_input_folder_or_a_file_is_refused(one_frame, tmp_path):
    folder = _copy(one_frame, tmp_path, ("f_1.png", "f_1.png"), ("scene.toml", "scene.toml"))
    before = (folder / "scene.toml").read_text()
    with pytest.raises(OutputError, match="input folder"):
        run_folder(folder, folder, SCENE)
    assert (folder / "scene.toml").read_text() == before
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="existing file"):
        run_folder(folder, tmp_path / "file", SCENE)


def test_a_second_run_on_one_out_is_refused_while_the_first_holds_it(one_frame, tmp_path):
    out = tmp_path / "out"
    with outdir.RunLock(out), pytest.raises(OutputError, match="another photoforce run"):
        run_folder(one_frame, out, SCENE)
    assert not (out / "summary.csv").exists()


def _idle_worker(started, release) -> None:
    """A forked pool worker that stays alive, idle, until released."""
    started.set()
    release.wait(60)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork start method only")
def test_a_worker_forked_during_a_run_does_not_keep_the_folder_locked(tmp_path):
    import multiprocessing

    out = tmp_path / "out"
    ctx = multiprocessing.get_context("fork")
    started, release = ctx.Event(), ctx.Event()
    with outdir.RunLock(out):
        worker = ctx.Process(target=_idle_worker, args=(started, release))
        worker.start()
        assert started.wait(30)
    try:
        with outdir.RunLock(out):  # the run ended: the folder is free though the worker lives
            assert worker.is_alive()
    finally:
        release.set()
        worker.join(10)


def test_a_full_disk_is_a_frame_error_naming_the_file_and_leaves_no_part(one_frame, tmp_path,
                                                                         monkeypatch):
    real = io.atomic_write_bytes

    def full(path, data):
        if str(path).endswith(".h5"):
            with io.atomic_path(path) as tmp:
                tmp.write_bytes(data[:10])
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr("photoforce.store.atomic_write_bytes", full)
    summary = run_folder(one_frame, tmp_path / "out", SCENE, strict=True)
    (message,) = summary["message"]
    assert summary["status"].iloc[0] == "error"
    assert "f_1.h5: cannot write (No space left on device)" in message
    assert not list((tmp_path / "out").rglob("*.part"))
    assert (tmp_path / "out" / "summary.csv").exists()


def test_stale_frames_of_an_earlier_run_are_fenced_off(one_frame, tmp_path):
    folder = _copy(one_frame, tmp_path, ("f_1.png", "a.png"), ("f_1.png", "b.png"))
    out = tmp_path / "out"
    run_folder(folder, out, SCENE, strict=True)
    assert len(read_run(out)) == 2
    (folder / "b.png").unlink()  # the next run has one frame, with another friction
    run_folder(folder, out, SCENE.replace(friction=0.3), strict=True)
    assert [p.name for p in (out / "frames").glob("*.h5")] == ["a.h5"]
    assert len(list((out / "stale").rglob("b.h5"))) == 1  # moved, not deleted
    assert len(read_run(out)) == 1
    assert not (out / "tracks.csv").exists()  # one frame: no tracks, none left from before


def test_a_frame_that_failed_now_is_not_read_from_an_older_store(one_frame, tmp_path):
    folder = _copy(one_frame, tmp_path, ("f_1.png", "a.png"), ("f_1.png", "b.png"))
    out = tmp_path / "out"
    run_folder(folder, out, SCENE, strict=True)
    (folder / "b.png").write_bytes((folder / "b.png").read_bytes()[:3000])  # now truncated
    summary = run_folder(folder, out, SCENE.replace(friction=0.3), strict=True)
    assert list(summary["status"]) == ["ok", "error"]
    assert len(read_run(out)) == 1 and not (out / "frames" / "b.h5").exists()


def test_resume_redoes_a_frame_whose_tables_are_missing(one_frame, tmp_path):
    out = tmp_path / "out"
    run_folder(one_frame, out, SCENE, strict=True)
    (out / "tables" / "f_1_grains.csv").unlink()  # killed between tables and store
    again = run_folder(one_frame, out, SCENE, strict=True)
    assert again["message"].iloc[0] == ""  # redone, not "resumed"
    assert (out / "tables" / "f_1_grains.csv").exists()


def test_a_store_with_an_external_link_is_refused(tmp_path):
    outside = tmp_path / "outside.h5"
    write_store(outside, {"grains": pd.DataFrame({"id": [1]})})
    store = tmp_path / "frames" / "x.h5"
    write_store(store, {"contacts": pd.DataFrame({"i": [0]})})
    with h5py.File(store, "a") as h5:
        h5["grains"] = h5py.ExternalLink(str(outside), "/grains")
    with pytest.raises(InputError, match="x.h5: not a readable photoforce store.*link"):
        read_store(store)
