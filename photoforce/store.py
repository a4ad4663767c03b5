"""Stores out: one HDF5 file per frame holding its tables and the scene that made them.

Layout of a frame store (``<frame>.h5``)::

    /attrs: photoforce_version and the metadata given (each as JSON text)
    /<table>/<column>   one 1-D dataset per column (strings as UTF-8)
    /<table>.attrs["columns"]  the column order

Written in one piece through :func:`photoforce.io.atomic_write_bytes`, so a store that
exists is complete; a store's tables are its own datasets (links are refused).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from photoforce import __version__
from photoforce.errors import InputError
from photoforce.io import atomic_write_bytes, display


def write_store(
    path: str | Path, tables: dict[str, pd.DataFrame], meta: dict | None = None
) -> Path:
    """Write tables and metadata (JSON-serialisable values) to an HDF5 store, atomically.

    The file is built in memory and written in one piece, so a full disk or a
    read-only folder is one :class:`~photoforce.errors.OutputError` naming the file
    (HDF5's own error path on a full disk is a cascade of messages, then a crash).
    """
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as h5:
        for key, value in {"photoforce_version": __version__, **(meta or {})}.items():
            h5.attrs[key] = json.dumps(value)
        for name, table in tables.items():
            group = h5.create_group(name)
            group.attrs["columns"] = json.dumps([str(c) for c in table.columns])
            for col in table.columns:
                values = table[col].to_numpy()
                if values.dtype.kind in "OUS":
                    group.create_dataset(
                        str(col),
                        data=values.astype(str).astype(object),
                        dtype=h5py.string_dtype(),
                    )
                else:
                    group.create_dataset(str(col), data=values)
    return atomic_write_bytes(path, buffer.getvalue())


def read_store(path: str | Path) -> tuple[dict[str, pd.DataFrame], dict]:
    """Read a store written by :func:`write_store`: (tables, metadata)."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as h5:
            meta = {key: json.loads(value) for key, value in h5.attrs.items()}
            tables = {}
            for name in h5:
                if not isinstance(h5.get(name, getlink=True), h5py.HardLink):
                    raise ValueError(f"{name!r} is a link (a store holds its own data only)")
                group = h5[name]
                columns = json.loads(group.attrs["columns"])
                data = {}
                for col in columns:
                    values = group[col][()]
                    if values.dtype.kind == "O":
                        values = np.array(
                            [v.decode() if isinstance(v, bytes) else v for v in values],
                            dtype=object,
                        )
                    data[col] = values
                tables[name] = pd.DataFrame(data, columns=columns)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise InputError(f"{display(path)}: not a readable photoforce store ({exc})") from None
    return tables, meta
