"""The output folder of a run: one writer at a time, a manifest, no stale frames.

Layout kept here (the per-frame files are the pipeline's)::

    OUT/.photoforce.lock      held (flock) while a run writes OUT
    OUT/run.json              the manifest: status "running" or "complete", the
                              frames of the latest run and each one's status
    OUT/stale/<when>/         frame files of earlier runs that the latest run did
                              not produce (moved, never mixed into analyses)

A frame's files are complete when its store exists (the pipeline writes the
tables first and the store last). Analyses read the frames that the latest
manifest marks ``ok`` (:func:`ok_frames`), so a frame that failed in this run
is never read from an older run's store.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import shutil
from pathlib import Path

from photoforce import __version__
from photoforce.errors import InputError, OutputError
from photoforce.io import atomic_write_text, display

log = logging.getLogger(__name__)

LOCK_NAME = ".photoforce.lock"
MANIFEST_NAME = "run.json"
FRAME_DIRS = ("frames", "tables")

_HELD_LOCKS: set[int] = set()  # descriptors of the locks this process holds


def _drop_held_locks_in_child() -> None:
    """In a forked child: close the inherited lock descriptors.

    A ``flock`` belongs to the open file, which a fork shares: a pool worker forked
    during a run would otherwise keep the output folder locked after the run ends.
    Closing the child's copy leaves the parent's lock in place.
    """
    for fd in _HELD_LOCKS:
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD_LOCKS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_drop_held_locks_in_child)


def check_out_dir(folder: Path, out_dir: Path) -> None:
    """One-line errors for an output folder that cannot be one.

    ``out_dir`` must not be the input folder (its scene.toml would be overwritten)
    and must not be an existing file.
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{display(out_dir)}: --out is an existing file, not a folder")
    if out_dir.resolve() == folder.resolve():
        raise OutputError(f"{display(out_dir)}: --out is the input folder; give another "
                          "folder (outputs would overwrite the folder's scene.toml)")


class RunLock:
    """An exclusive lock on an output folder for the duration of a run (a context manager).

    A second run on the same folder gets a one-line :class:`OutputError` at once.
    The lock is the kernel's (``flock``): a killed run leaves no lock behind, and
    processes forked while it is held (pool workers) do not keep it. On systems
    without ``fcntl`` no lock is taken.
    """

    def __init__(self, out_dir: Path):
        self.path = out_dir / LOCK_NAME
        self._fh = None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:  # Windows: no advisory locks here
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "a+")  # noqa: SIM115 (held for the run)
        except OSError as exc:
            raise OutputError(f"{display(self.path.parent)}: cannot write "
                              f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._fh.seek(0)
            holder = self._fh.read().strip() or "?"
            self._fh.close()
            self._fh = None
            raise OutputError(f"{display(self.path.parent)}: another photoforce run (pid "
                              f"{holder}) is writing this folder; wait for it or use another "
                              "--out") from None
        _HELD_LOCKS.add(self._fh.fileno())
        self._fh.seek(0)
        self._fh.truncate()
        self._fh.write(str(os.getpid()))
        self._fh.flush()
        return self

    def __exit__(self, *exc):
        if self._fh is not None:
            _HELD_LOCKS.discard(self._fh.fileno())
            self._fh.close()  # closing releases the flock
            self._fh = None


class Manifest:
    """``OUT/run.json``: the latest run's frames and their status, rewritten atomically."""

    def __init__(self, out_dir: Path, folder: Path):
        self.path = out_dir / MANIFEST_NAME
        self.doc = {"photoforce_version": __version__, "status": "running",
                    "input": display(folder), "started": _now(), "finished": None,
                    "frames": {}}
        self._write()

    def frame(self, name: str, status: str) -> None:
        """Record one frame's status ("ok" or "error")."""
        self.doc["frames"][name] = status
        self._write()

    def complete(self) -> None:
        """Mark the run complete (every frame of the folder visited)."""
        self.doc.update(status="complete", finished=_now())
        self._write()

    def _write(self) -> None:
        atomic_write_text(self.path, json.dumps(self.doc, indent=2) + "\n")


def remove_partials(out_dir: Path) -> int:
    """Delete the temporary ``.*.part`` files that a killed run left; returns how many.

    Called with the folder locked, so no other run is writing them.
    """
    partials = [p for p in out_dir.rglob(".*.part") if p.is_file()]
    for path in partials:
        path.unlink(missing_ok=True)
    return len(partials)


def fence_stale(out_dir: Path, ok: list[str]) -> list[str]:
    """Move frame files that the latest run did not produce ok into ``OUT/stale/<when>/``.

    Returns the names of the frames moved. Nothing is deleted: an older run's
    results stay on disk, but out of the way of analyses and of the report.
    """
    keep = set(ok)
    moved: set[str] = set()
    target = out_dir / "stale" / _now().replace(":", "")
    for sub in FRAME_DIRS:
        for path in sorted((out_dir / sub).glob("*")):
            name = _frame_of(path, sub)
            if name is None or name in keep:
                continue
            (target / sub).mkdir(parents=True, exist_ok=True)
            shutil.move(str(path), target / sub / path.name)
            moved.add(name)
    if moved:
        log.warning("%s: moved %d stale frame(s) of earlier runs to %s", display(out_dir),
                    len(moved), display(target))
    return sorted(moved)


def ok_frames(out_dir: Path) -> list[str] | None:
    """The frames the latest run marks ok, in run order; None for outputs without a manifest.

    An incomplete run (interrupted) is read as far as it got, with a warning.
    """
    path = out_dir / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
        frames = doc["frames"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{display(path)}: not a readable run manifest ({exc})") from None
    if doc.get("status") != "complete":
        log.warning("%s: the run did not finish; reading the %d frame(s) it completed",
                    display(out_dir), sum(s == "ok" for s in frames.values()))
    return [name for name, status in frames.items() if status == "ok"]


def _frame_of(path: Path, sub: str) -> str | None:
    """The frame a file of ``frames/`` or ``tables/`` belongs to (None for other files)."""
    if path.name.startswith(".") or not path.is_file():
        return None
    if sub == "frames":
        return path.name[:-3] if path.name.endswith(".h5") else None
    for tail in ("_grains.csv", "_contacts.csv"):
        if path.name.endswith(tail):
            return path.name[: -len(tail)]
    return None


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
