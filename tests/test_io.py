"""Reading image folders: layouts, formats, order, and one-line errors per frame."""

import cv2
import numpy as np
import pytest

from photoforce.config import Scene, SizeClass
from photoforce.io import FrameError, iter_frames, list_frames, read_frame, write_image

RGB = Scene(meters_per_pixel=1e-4, fringe_value=200.0, size_classes=(SizeClass("s", 10.0),))
PAIR = RGB.replace(layout="pair")


def rgb_image(seed, dtype=np.uint8, shape=(40, 50)):
    full = np.iinfo(dtype).max
    return np.random.default_rng(seed).integers(0, full, (*shape, 3), endpoint=True).astype(dtype)


def test_rgb_folder_natural_order_channels_and_formats(tmp_path):
    images = {}
    for n, (name, dtype) in enumerate([("frame_10.png", np.uint16), ("frame_2.tif", np.uint8),
                                       ("frame_1.png", np.uint8)]):
        images[name] = rgb_image(n, dtype)
        images[name][0, 0] = np.iinfo(dtype).max  # one saturated pixel
        write_image(tmp_path / name, images[name])
    (tmp_path / "notes.txt").write_text("not an image")
    refs = list_frames(tmp_path, RGB)
    assert [r.name for r in refs] == ["frame_1", "frame_2", "frame_10"]
    frame = read_frame(refs[2], RGB)
    img = images["frame_10.png"]
    assert frame.bit_depth == 16 and frame.fringe.dtype == float
    assert np.allclose(frame.fringe, img[..., 1] / 65535) and np.allclose(
        frame.particle, img[..., 0] / 65535)
    assert (frame.saturated == (img[..., 1] == 65535)).all() and frame.saturated.any()


def test_jpeg_and_content_sniffing(tmp_path):
    img = rgb_image(0)
    write_image(tmp_path / "a.jpg", img)
    write_image(tmp_path / "b.tif", img)
    (tmp_path / "b.tif").rename(tmp_path / "b.jpg")  # a TIFF with the wrong extension
    frames = {r.name: read_frame(r, RGB) for r in list_frames(tmp_path, RGB)}
    assert frames["b"].bit_depth == 8 and np.allclose(frames["b"].fringe, img[..., 1] / 255)
    assert np.abs(frames["a"].fringe - img[..., 1] / 255).mean() < 0.2  # lossy, but read


def test_pair_layout_and_errors_one_line_per_frame(tmp_path):
    grey = rgb_image(0)[..., 0]
    for stem in ("run_1", "run_2", "run_3", "run_4"):
        write_image(tmp_path / f"{stem}_pol.png", grey)
        write_image(tmp_path / f"{stem}_unpol.tif", grey // 2)
    (tmp_path / "run_2_unpol.tif").unlink()  # missing partner
    data = (tmp_path / "run_3_pol.png").read_bytes()
    (tmp_path / "run_3_pol.png").write_bytes(data[: len(data) // 2])  # truncated
    write_image(tmp_path / "run_4_pol.png", np.zeros((30, 30), np.uint8))  # wrong size
    write_image(tmp_path / "run_4_unpol.tif", np.zeros((30, 30), np.uint8))
    write_image(tmp_path / "run_5_pol.png", rgb_image(1))  # colour in a pair layout
    write_image(tmp_path / "run_5_unpol.png", grey)
    results = dict((ref.name, out) for ref, out in iter_frames(tmp_path, PAIR.replace(
        same_size=True)))
    assert list(results) == ["run_1", "run_2", "run_3", "run_4", "run_5"]
    ok = results["run_1"]
    assert np.allclose(ok.fringe, grey / 255) and np.allclose(ok.particle, (grey // 2) / 255)
    problems = {"run_2": "missing partner", "run_3": "truncated",
                "run_4": "differs from the folder's", "run_5": "single-channel"}
    for name, words in problems.items():
        err = results[name]
        assert isinstance(err, FrameError), name
        assert words in str(err) and "\n" not in str(err) and name in str(err)


def test_rgb_layout_needs_three_channels_and_unknown_content_fails(tmp_path):
    write_image(tmp_path / "grey.png", np.zeros((10, 10), np.uint8))
    (tmp_path / "junk.png").write_bytes(b"GIF89a not really")
    out = dict((r.name, e) for r, e in iter_frames(tmp_path, RGB))
    assert "3 channels" in str(out["grey"]) and "unknown content" in str(out["junk"])
    ok, buf = cv2.imencode(".jpg", rgb_image(0))
    (tmp_path / "cut.jpg").write_bytes(buf.tobytes()[:-200])
    with pytest.raises(FrameError, match="truncated JPEG"):
        read_frame(next(r for r in list_frames(tmp_path, RGB) if r.name == "cut"), RGB)


def test_empty_or_missing_folder(tmp_path):
    with pytest.raises(FrameError, match="no frames") as err:
        list_frames(tmp_path, PAIR)
    assert str(tmp_path) in str(err.value)
    with pytest.raises(FrameError, match="not found"):
        list_frames(tmp_path / "nope", RGB)


def test_mid_file_corrupt_jpeg_is_refused_clean_and_trailing_bytes_read(tmp_path):
    # garbled bytes in the middle of the scan: libjpeg warns and decodes on (a frame
    # with 40 of 120 disks was accepted); the reader refuses it, naming the file
    from pathlib import Path
    sample = Path(__file__).resolve().parents[1] / "sample_data" / "biax_0001.png"
    image = cv2.imread(str(sample), cv2.IMREAD_UNCHANGED)
    data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    (tmp_path / "clean.jpg").write_bytes(data)
    (tmp_path / "trailer.jpg").write_bytes(data + b"\0" * 64 + b"camera trailer")
    garbled = bytearray(data)
    garbled[len(data) // 2: len(data) // 2 + 64] = np.random.default_rng(1).integers(
        0, 256, 64, dtype=np.uint8).tobytes()
    (tmp_path / "garbled.jpg").write_bytes(bytes(garbled))
    refs = {r.name: r for r in list_frames(tmp_path, RGB)}
    clean = read_frame(refs["clean"], RGB)
    assert clean.shape == image.shape[:2]
    assert np.array_equal(read_frame(refs["trailer"], RGB).fringe, clean.fringe)
    with pytest.raises(FrameError) as err:
        read_frame(refs["garbled"], RGB)
    message = str(err.value)
    assert "\n" not in message and "garbled.jpg" in message and "corrupt JPEG" in message
