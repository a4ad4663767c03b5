"""Tracking: stable ids under small motion, shuffling, appearing and vanishing grains."""

import numpy as np
import pandas as pd

from photoforce.track import link_frames


def lattice(n=12, spacing=60.0, r=20.0):
    gx, gy = np.meshgrid(np.arange(n), np.arange(n))
    size = np.where((gx + gy) % 3 == 0, "large", "small")
    return pd.DataFrame({"x_px": gx.ravel() * spacing, "y_px": gy.ravel() * spacing,
                         "r_px": np.where(size.ravel() == "large", 1.4 * r, r),
                         "size_class": size.ravel()})


def test_ids_follow_grains_through_motion_and_shuffles():
    rng = np.random.default_rng(0)
    base = lattice()
    frames, truth = [], []
    for t in range(5):
        moved = base.copy()
        moved[["x_px", "y_px"]] += t * np.array([3.0, -2.0]) + rng.normal(0, 0.7, (len(base), 2))
        order = rng.permutation(len(base))
        frames.append(moved.iloc[order].reset_index(drop=True))
        truth.append(order)
    linked = link_frames(frames)
    first = dict(zip(truth[0], linked[0].track_id, strict=True))
    for order, table in zip(truth, linked, strict=True):
        assert [first[o] for o in order] == table.track_id.tolist()
        assert "track_id" not in frames[0]  # inputs untouched


def test_new_and_lost_grains_and_size_classes():
    a = lattice(4)
    b = a.drop(index=[0]).copy()
    b.loc[len(a)] = [500.0, 500.0, 20.0, "small"]  # a newcomer
    c = b.copy()
    c.loc[1, "size_class"] = "large"  # a grain cannot change class: a new track
    la, lb, lc = link_frames([a, b, c])
    assert lb.track_id.loc[1:15].tolist() == la.track_id.loc[1:15].tolist()
    assert lb.track_id.iloc[-1] == len(a)  # new id
    assert lc.track_id.loc[1] not in set(lb.track_id)
    assert link_frames([]) == []
