"""Progress of a run on the terminal: bars on a TTY, plain lines elsewhere.

:class:`RunProgress` shows one bar over the frames and, inside it, one over the
grains of the frame being solved (tqdm). Where the stream is not a terminal (a
log file, a batch job) or with ``bars=False`` it prints one plain line per
frame instead, so logs stay readable; ``enabled=False`` prints nothing.
"""

from __future__ import annotations

import sys
from typing import TextIO


class RunProgress:
    """Progress of a folder run over ``total`` frames, written to ``stream`` (stderr).

    Parameters
    ----------
    total
        Number of frames the run will visit.
    bars
        Bars where the stream is a terminal; plain lines otherwise. None: decide by
        ``stream.isatty()``.
    enabled
        False: print nothing at all.
    """

    def __init__(self, total: int, *, bars: bool | None = None, enabled: bool = True,
                 stream: TextIO | None = None):
        self.total = total
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.bars = enabled and (self.stream.isatty() if bars is None else bars)
        self._done = 0
        self._frames = self._grains = None
        if self.bars:
            from tqdm import tqdm

            self._tqdm = tqdm
            self._frames = tqdm(total=total, unit="frame", desc="frames", file=self.stream,
                                position=0, dynamic_ncols=True)

    def grains(self, name: str):
        """A ``progress(done, total)`` callback for the grains of frame ``name`` (or None)."""
        if not self.bars:
            return None
        self._close_grains()
        self._grains = self._tqdm(total=0, unit="grain", desc=f"  {name}", file=self.stream,
                                  position=1, leave=False, dynamic_ncols=True)

        def update(done: int, total: int) -> None:
            if self._grains.total != total:
                self._grains.reset(total=total)
            self._grains.update(done - self._grains.n)

        return update

    def frame_done(self, row: dict) -> None:
        """One frame finished (``row``: its summary row: frame, status, message, …)."""
        self._done += 1
        self._close_grains()
        if not self.enabled:
            return
        if self.bars:
            self._frames.set_postfix_str(f"{row['frame']}: {row['status']}")
            self._frames.update(1)
            return
        if row["status"] == "ok":
            detail = (f"{row.get('n_grains', '?')} grains, {row.get('n_contacts', '?')} contacts, "
                      f"{row.get('seconds', float('nan')):.1f} s")
            if row.get("message"):
                detail += f" ({row['message']})"
        else:
            detail = row.get("message", "")
        print(f"[{self._done}/{self.total}] {row['frame']}: {row['status']}, {detail}",
              file=self.stream, flush=True)

    def _close_grains(self) -> None:
        if self._grains is not None:
            self._grains.close()
            self._grains = None

    def close(self) -> None:
        """Close the bars (idempotent)."""
        self._close_grains()
        if self._frames is not None:
            self._frames.close()
            self._frames = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
