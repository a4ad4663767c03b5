"""Which frames make a state: selection by number and grouping (DESIGN.md §5).

:func:`select_frames` keeps frames by number (``"1:10,15"``, inclusive, parsed by
:func:`parse_numbers`; :func:`frame_numbers` numbers them from their labels);
:func:`group_states` groups them into states: ``"all"``, ``"step"`` / ``"step:K"``
or ``"gamma:N"``.
"""

from __future__ import annotations

import re

import numpy as np

from photoforce.errors import InputError
from photoforce.states.qc import PreparedFrame


def parse_numbers(spec: str) -> list[tuple[int, int]]:
    """``"1:10,15"`` → [(1, 10), (15, 15)]: inclusive ranges of frame numbers."""
    out = []
    for part in spec.split(","):
        lo, _, hi = part.strip().partition(":")
        try:
            out.append((int(lo), int(hi or lo)))
        except ValueError:
            raise InputError(f"frames: {part.strip()!r} is not a number or a range a:b "
                             f"(in {spec!r})") from None
    return out


def select_frames(frames: list[PreparedFrame], spec: str | None) -> list[PreparedFrame]:
    """The frames whose number lies in one of the inclusive ranges of ``spec`` (None: all)."""
    if spec is None:
        return list(frames)
    ranges = parse_numbers(spec)
    return [f for f in frames if any(lo <= f.number <= hi for lo, hi in ranges)]


def group_states(frames: list[PreparedFrame], mode: str = "all") -> list[tuple[str, list]]:
    """Group frames (in order) into states: [(name, frames), …]; see the module docstring."""
    kind, _, arg = mode.partition(":")
    if kind == "all" and not arg:
        return [("all", list(frames))]
    try:
        size = int(arg) if arg else 1
    except ValueError:
        size = 0
    if kind not in ("step", "gamma") or size < 1 or (kind == "gamma" and not arg):
        raise InputError(f"states: {mode!r} is not all, step, step:K or gamma:N (K, N >= 1)")
    if kind == "step":
        chunks = [frames[k:k + size] for k in range(0, len(frames), size)]
        return [(f"frames_{c[0].number}" + (f"-{c[-1].number}" if len(c) > 1 else ""), c)
                for c in chunks]
    gamma = np.array([f.qc["gamma_total"] / max(f.qc["n_measured"], 1) for f in frames])
    order = np.argsort(gamma, kind="stable")
    return [(f"gamma_{k + 1}", [frames[i] for i in sorted(part)])
            for k, part in enumerate(np.array_split(order, min(size, len(frames)))) if len(part)]

def frame_numbers(labels: list[str]) -> list[int]:
    """A number for each frame label: its last integer (``biax_0012`` → 12), else 1, 2, …."""
    found = [re.findall(r"\d+", str(label)) for label in labels]
    if all(found) and len({int(f[-1]) for f in found}) == len(labels):
        return [int(f[-1]) for f in found]
    return list(range(1, len(labels) + 1))
