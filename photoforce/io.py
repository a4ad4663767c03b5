"""Files in and out: atomic writes of images, tables and text.

Every output is written to a temporary file beside its target and moved into
place with ``os.replace``, so an interrupted run never leaves a half-written
file behind and a rerun can tell finished outputs from missing ones.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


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


def write_image(path: str | Path, image: np.ndarray) -> Path:
    """An 8- or 16-bit image (grey (H, W) or RGB (H, W, 3), RGB order) in the format of the suffix."""
    path = Path(path)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: image must be uint8 or uint16, got {image.dtype}")
    if image.ndim == 3:
        image = image[..., ::-1]  # OpenCV writes BGR
    ok, buffer = cv2.imencode(path.suffix, np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"{path}: OpenCV cannot encode an image of this kind")
    return atomic_write_bytes(path, buffer.tobytes())
