"""Files in and out: image frames in; atomic writes of images, tables and text.

Every output is written to a temporary file beside its target and moved into
place with ``os.replace``, so an interrupted run never leaves a half-written
file behind and a rerun can tell finished outputs from missing ones.
"""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
import threading
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from photoforce.config import CHANNELS
from photoforce.errors import InputError, OutputError


def display(text) -> str:
    """A path or name as printable text: bytes that are not UTF-8 shown as ``\\xNN``.

    File names on POSIX are bytes; Python decodes the non-UTF-8 ones to lone
    surrogates, which no UTF-8 file or terminal accepts.
    """
    return str(text).encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block ends.

    If the block raises, the temporary file is removed and ``path`` is untouched; an
    OS error (disk full, read-only folder) becomes a one-line
    :class:`~photoforce.errors.OutputError` naming ``path``. The file gets the usual
    permissions (0666 less the umask), not mkstemp's 0600.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"{display(path)}: cannot write ({exc.strerror or exc})") from None
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{display(path)}: cannot write ({exc.strerror or exc})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, then rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` as UTF-8 atomically (stray surrogates of odd file names escaped)."""
    return atomic_write_bytes(path, text.encode("utf-8", "backslashreplace"))


def write_json(path: str | Path, obj) -> Path:
    """JSON with numpy scalars and arrays converted; atomic."""

    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"cannot write {type(o).__name__} to JSON")

    return atomic_write_text(path, json.dumps(obj, indent=2, default=default) + "\n")


def write_csv(path: str | Path, table: pd.DataFrame) -> Path:
    """A table as CSV, full float precision; atomic."""
    return atomic_write_text(path, table.to_csv(index=False, float_format="%.10g"))


def encode_image(image: np.ndarray, suffix: str) -> bytes:
    """An 8/16-bit image, grey (H, W) or RGB (H, W, 3), encoded in the format of ``suffix``."""
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"image must be uint8 or uint16, got {image.dtype}")
    if image.ndim == 3:
        image = image[..., ::-1]  # OpenCV writes BGR
    ok, buffer = cv2.imencode(suffix, np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"OpenCV cannot encode a {image.dtype} image as {suffix}")
    return buffer.tobytes()


def write_image(path: str | Path, image: np.ndarray) -> Path:
    """Write an 8/16-bit image, grey (H, W) or RGB (H, W, 3), in the format of the suffix."""
    path = Path(path)
    try:
        data = encode_image(image, path.suffix)
    except ValueError as exc:
        raise ValueError(f"{display(path)}: {exc}") from None
    return atomic_write_bytes(path, data)


# --------------------------------------------------------------------------------------
# frames in

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
_SIGNATURES = {
    b"\x89PNG\r\n\x1a\n": "PNG",
    b"II*\x00": "TIFF",
    b"MM\x00*": "TIFF",
    b"\xff\xd8\xff": "JPEG",
}


class FrameError(InputError):
    """A frame that cannot be read; the message is one line naming the file and the problem."""


@dataclass(frozen=True)
class FrameRef:
    """One frame of a folder: its name and image paths (fringe/particle; one path for the
    rgb and single layouts).

    In the pair layout ``fringe_path`` or ``particle_path`` is None where the partner
    image is missing; :func:`read_frame` then raises a :class:`FrameError`, as it
    does with ``problem`` when the folder itself makes the frame ambiguous.
    """

    name: str
    fringe_path: Path | None
    particle_path: Path | None
    problem: str | None = None  # why the frame cannot be read (a one-line FrameError)

    @property
    def paths(self) -> tuple[Path, ...]:
        return tuple(dict.fromkeys(p for p in (self.fringe_path, self.particle_path) if p))


@dataclass
class Frame:
    """A frame's two images as float arrays in [0, 1] (fraction of full scale).

    ``saturated`` marks fringe pixels at full scale; ``bit_depth`` is 8 or 16. In the
    single layout ``particle`` is the very array ``fringe`` (one image holds disks and
    fringes; detection reads it as such, ``scene.layout``).
    """

    name: str
    paths: tuple[Path, ...]
    fringe: np.ndarray
    particle: np.ndarray
    bit_depth: int
    saturated: np.ndarray

    @property
    def path(self) -> Path:
        return self.paths[0]

    @property
    def shape(self) -> tuple[int, int]:
        return self.fringe.shape


def natural_key(name: str) -> tuple:
    """Sort key that orders embedded numbers by value: frame_2 before frame_10."""
    return tuple(int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name))


def sniff_format(path: Path) -> str | None:
    """'PNG', 'TIFF' or 'JPEG' from the file's first bytes (not its name); None otherwise."""
    try:
        with path.open("rb") as fh:
            head = fh.read(8)
    except OSError:
        return None
    return next((fmt for sig, fmt in _SIGNATURES.items() if head.startswith(sig)), None)


def _glob_regex(pattern: str) -> re.Pattern:
    """A glob (``*``, ``?``) as a regex whose groups capture what each wildcard matched."""
    parts = ["(.*)" if ch == "*" else "(.)" if ch == "?" else re.escape(ch) for ch in pattern]
    return re.compile("".join(parts) + r"\Z", re.IGNORECASE)


def _stem_pattern(pattern: str) -> str:
    """The pattern without a trailing suffix wildcard (``*_pol.*`` → ``*_pol``)."""
    return pattern[:-2] if pattern.endswith(".*") else pattern


def _pair_key(path: Path, regex: re.Pattern, on_stem: bool) -> str | None:
    match = regex.match(path.stem if on_stem else path.name)
    return None if match is None else "*".join(match.groups())


def _pair_ref(key: str, roles: dict[str, list[Path]]) -> FrameRef:
    """The FrameRef of one pair key; more than one file for a role makes it ambiguous."""
    fringe, particle = roles.get("fringe", [None]), roles.get("particle", [None])
    problem = None
    for role, paths in (("polarized", fringe), ("unpolarized", particle)):
        if len(paths) > 1:
            names = " and ".join(display(p) for p in sorted(paths))
            problem = f"{names}: {len(paths)} {role} images for frame {key!r}; keep one"
    return FrameRef(key, sorted(fringe, key=str)[0], sorted(particle, key=str)[0], problem)


def list_frames(folder: str | Path, scene) -> list[FrameRef]:
    """The frames of an image folder in acquisition order (natural sort of the names).

    rgb and single layouts: every file with an image suffix or an image signature is
    one frame, named by its stem (by its full name where two files share a stem).
    pair layout: files matching ``scene.polarized_pattern`` (fringes) and
    ``scene.unpolarized_pattern`` (disks) are paired by what the wildcards matched
    (the file suffix may differ); an unpaired file gives a FrameRef with a None
    partner, two candidates for one role a FrameRef whose ``problem`` names both.
    Frame names are printable (:func:`display`). Hidden files are skipped. An absent
    or empty folder is a FrameError.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FrameError(f"{display(folder)}: image folder not found")
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    if scene.layout != "pair":
        images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES or sniff_format(p)]
        stems = Counter(display(p.stem) for p in images)
        # two files with one stem (x.png, x.tif) are two frames, named by their full names
        refs = [FrameRef(display(p.stem if stems[display(p.stem)] == 1 else p.name), p, p)
                for p in images]
    else:
        found: dict[str, dict[str, list[Path]]] = {}
        for role, pattern in (("fringe", scene.polarized_pattern),
                              ("particle", scene.unpolarized_pattern)):
            on_stem = pattern != _stem_pattern(pattern)
            regex = _glob_regex(_stem_pattern(pattern))
            for p in files:
                key = _pair_key(p, regex, on_stem)
                if key is not None:
                    found.setdefault(display(key), {}).setdefault(role, []).append(p)
        refs = [_pair_ref(key, roles) for key, roles in found.items()]
    if not refs:
        what = ("image files" if scene.layout != "pair" else
                f"files matching {scene.polarized_pattern!r} or {scene.unpolarized_pattern!r}")
        raise FrameError(f"{display(folder)}: no frames (no {what})")
    return sorted(refs, key=lambda r: natural_key(r.name))


def _complete(data: bytes, fmt: str) -> bool:
    """Whether a PNG/JPEG byte string holds a whole image (IEND chunk / EOI after the scans).

    Bytes after the end (a camera's trailer, padding) are allowed.
    """
    if fmt == "PNG":  # an IEND chunk: zero length, its type, then 4 CRC bytes
        end = data.rfind(b"IEND")
        return end >= 12 and data[end - 4:end] == b"\0\0\0\0" and len(data) >= end + 8
    if fmt == "JPEG":  # the end-of-image marker after the last scan (bytes may trail it)
        return data.rfind(b"\xff\xd9") > data.rfind(b"\xff\xda") >= 0
    return True  # TIFF: the decoder itself fails on missing strips


JPEG_CORRUPT = ("Corrupt JPEG data", "Premature end of JPEG file")
"""How libjpeg's warnings of damaged entropy-coded data begin (it decodes on regardless)."""

_STDERR_LOCK = threading.Lock()


def _decode_jpeg(data: bytes) -> tuple[np.ndarray | None, list[str]]:
    """A JPEG decoded by OpenCV, and the warnings libjpeg wrote meanwhile (one a line).

    libjpeg reports damaged data (garbled bytes in the middle of a scan) only as warnings
    on the process's standard error and decodes on, filling in what it cannot read; OpenCV
    gives no other access to them. File descriptor 2 is pointed at a temporary file for
    the decode (one decode at a time), and what else was written there is passed on.
    A process without a standard error decodes without the check.
    """
    with _STDERR_LOCK, tempfile.TemporaryFile() as capture:
        if sys.stderr is not None:
            sys.stderr.flush()
        try:
            saved = os.dup(2)
        except OSError:
            return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), []
        try:
            os.dup2(capture.fileno(), 2)
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        capture.seek(0)
        text = capture.read().decode("utf-8", "replace")
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    other = [line for line in lines if not line.startswith(JPEG_CORRUPT)]
    if other and sys.stderr is not None:
        print("\n".join(other), file=sys.stderr)
    return image, lines


def read_image(path: Path) -> np.ndarray:
    """Decode an 8/16-bit PNG, TIFF or JPEG by its content; (H, W) grey or (H, W, 3) RGB."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameError(f"{display(path)}: cannot read ({exc.strerror or exc})") from None
    fmt = next((f for sig, f in _SIGNATURES.items() if data.startswith(sig)), None)
    if fmt is None:
        raise FrameError(f"{display(path)}: not a PNG, TIFF or JPEG image (unknown content)")
    if not _complete(data, fmt):
        raise FrameError(f"{display(path)}: truncated {fmt} file")
    if fmt == "JPEG":
        image, warnings = _decode_jpeg(data)
        corrupt = [w for w in warnings if w.startswith(JPEG_CORRUPT)]
        if corrupt:
            raise FrameError(f"{display(path)}: corrupt JPEG data ({corrupt[0]})")
    else:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise FrameError(f"{display(path)}: unreadable or truncated {fmt} file")
    if image.dtype not in (np.uint8, np.uint16):
        raise FrameError(f"{display(path)}: {image.dtype} pixels; only 8- and 16-bit images "
                         "are read")
    if image.ndim == 3:
        if image.shape[2] not in (3, 4):
            raise FrameError(f"{display(path)}: {image.shape[2]} channels; expected 1, 3 or 4")
        image = image[..., 2::-1]  # BGR(A) → RGB, alpha dropped
    return image


def _grey(image: np.ndarray, path: Path) -> np.ndarray:
    """A single-channel image; an RGB image is accepted only if its channels are equal."""
    if image.ndim == 3:
        if not ((image[..., 0] == image[..., 1]).all() and (image[..., 1] == image[..., 2]).all()):
            raise FrameError(f"{display(path)}: colour image with 3 channels; the pair layout "
                             "needs single-channel images")
        image = image[..., 0]
    return image


def _single(image: np.ndarray, channel: str) -> np.ndarray:
    """The one image of the single layout: a grey image as it is (also one stored as RGB
    with equal channels), else the scene's ``channel`` of a colour image."""
    if image.ndim == 3 and not ((image[..., 0] == image[..., 1]).all()
                                and (image[..., 1] == image[..., 2]).all()):
        return image[..., CHANNELS.index(channel)]
    return image[..., 0] if image.ndim == 3 else image


def read_frame(ref: FrameRef, scene, *, shape: tuple[int, int] | None = None) -> Frame:
    """Read one frame in the scene's layout; ``shape`` (rows, cols) that it must have.

    rgb: one colour image, fringes and disks in ``scene.fringe_channel`` and
    ``scene.particle_channel``; pair: the polarized and unpolarized images; single: one
    image, grey or ``scene.channel`` of a colour image, that is fringe and particle
    image at once. Any problem is a one-line :class:`FrameError` naming the file.
    """
    if ref.problem:
        raise FrameError(ref.problem)
    if scene.layout == "single":
        path = ref.fringe_path or ref.particle_path
        fringe = particle = _single(read_image(path), scene.channel)
    elif scene.layout == "rgb":
        path = ref.fringe_path or ref.particle_path
        image = read_image(path)
        if image.ndim != 3:
            raise FrameError(f"{display(path)}: single-channel image; the rgb layout needs "
                             "3 channels")
        fringe = image[..., CHANNELS.index(scene.fringe_channel)]
        particle = image[..., CHANNELS.index(scene.particle_channel)]
    else:
        for have, role, pattern in ((ref.fringe_path, "polarized", scene.polarized_pattern),
                                    (ref.particle_path, "unpolarized",
                                     scene.unpolarized_pattern)):
            if have is None:
                other = ref.fringe_path or ref.particle_path
                raise FrameError(f"{display(other)}: missing partner: no {role} image "
                                 f"(pattern {pattern!r}) for frame {ref.name!r}")
        fringe = _grey(read_image(ref.fringe_path), ref.fringe_path)
        particle = _grey(read_image(ref.particle_path), ref.particle_path)
        if particle.shape != fringe.shape:
            raise FrameError(f"{display(ref.particle_path)}: size "
                             f"{particle.shape[1]}x{particle.shape[0]} differs from its "
                             f"partner's {fringe.shape[1]}x{fringe.shape[0]}")
        if particle.dtype != fringe.dtype:
            raise FrameError(f"{display(ref.particle_path)}: bit depth differs from its partner's")
    path = ref.paths[0]
    if shape is not None and tuple(fringe.shape) != tuple(shape):
        raise FrameError(f"{display(path)}: size {fringe.shape[1]}x{fringe.shape[0]} differs from "
                         f"the folder's {shape[1]}x{shape[0]} (scene images.same_size)")
    full = float(np.iinfo(fringe.dtype).max)
    fringe_float = fringe / full
    return Frame(
        name=ref.name,
        paths=ref.paths,
        fringe=fringe_float,
        particle=fringe_float if particle is fringe else particle / full,
        bit_depth=8 if fringe.dtype == np.uint8 else 16,
        saturated=fringe == full,
    )


def frame_from_arrays(name: str, fringe: np.ndarray, particle: np.ndarray) -> Frame:
    """A :class:`Frame` from two images in memory: uint8/uint16 counts or floats in [0, 1].

    Float images are taken as fractions of full scale (bit depth 16, saturated where
    ≥ 1); a shape or dtype mismatch, a colour array or values outside [0, 1] is a
    one-line :class:`FrameError`.
    """
    fringe, particle = np.asarray(fringe), np.asarray(particle)
    if fringe.ndim != 2 or fringe.shape != particle.shape:
        raise FrameError(f"{name}: fringe {fringe.shape} and particle {particle.shape} images "
                         "must be 2-D and of one shape")
    if fringe.dtype in (np.uint8, np.uint16) and particle.dtype == fringe.dtype:
        full = float(np.iinfo(fringe.dtype).max)
        return Frame(name=name, paths=(), fringe=fringe / full, particle=particle / full,
                     bit_depth=8 if fringe.dtype == np.uint8 else 16, saturated=fringe == full)
    if fringe.dtype.kind != "f" or particle.dtype.kind != "f":
        raise FrameError(f"{name}: images must both be uint8, both uint16, or float in [0, 1]; "
                         f"got {fringe.dtype} and {particle.dtype}")
    for what, image in (("fringe", fringe), ("particle", particle)):
        if not (np.isfinite(image).all() and image.min() >= 0.0 and image.max() <= 1.0):
            raise FrameError(f"{name}: {what} image must be finite and in [0, 1] "
                             "(fractions of full scale)")
    return Frame(name=name, paths=(), fringe=fringe.astype(float),
                 particle=particle.astype(float), bit_depth=16, saturated=fringe >= 1.0)


def iter_frames(folder: str | Path, scene):
    """Yield ``(ref, Frame or FrameError)`` for each frame of a folder, in order.

    A frame that cannot be read yields its error and the others go on. Every frame
    is taken at its own size, unless ``scene.same_size`` (a time series, where a
    size change means a mislabelled file): then a frame whose size differs from the
    folder's most common size is an error (a stray small image sorting first does
    not make every other frame fail). That check reads the folder twice.
    """
    refs = list_frames(folder, scene)
    shape = _common_shape(refs, scene) if scene.same_size else None
    for ref in refs:
        try:
            frame = read_frame(ref, scene, shape=shape)
        except FrameError as exc:
            yield ref, exc
            continue
        yield ref, frame


def _common_shape(refs: list[FrameRef], scene) -> tuple[int, int] | None:
    """The most common (rows, cols) of the readable frames (the first such on a tie)."""
    shapes = []
    for ref in refs:
        try:
            shapes.append(read_frame(ref, scene).shape)
        except FrameError:
            continue
    return Counter(shapes).most_common(1)[0][0] if shapes else None
