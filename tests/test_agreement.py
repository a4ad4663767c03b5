"""A grain whose own fit its neighbours' fits contradict is flagged, not trusted (issue 12:
"a fit that is not trusted is flagged, never passed with a wrong force"; issue 11: the
two-sided agreement as a truth-free check).

Known answers: tables of two-sided fits with one wrong grain drawn in, and a model-mismatch
frame (all departures at once) whose rescued five-contact grain fits its pixels as well as
its neighbours fit theirs but carries contacts 7–16 % off.
"""

import numpy as np
import pandas as pd
import pytest

from photoforce.mismatch import Effects
from photoforce.solve import agreement, solve_frame, solve_options


def _sides(pairs, disagreement, load=1.0):
    """A two-sided table (quality.two_sided's columns) of grain pairs, ``disagreement``
    per contact (a number or one per pair), both sides of load ``load`` N."""
    n = len(pairs)
    return pd.DataFrame({"contact_id": np.arange(n), "i": [p[0] for p in pairs],
                         "j": [p[1] for p in pairs], "f_i": np.broadcast_to(load, n),
                         "f_j": np.broadcast_to(load, n),
                         "disagreement": np.broadcast_to(disagreement, n).astype(float)})


LIMITS = solve_options("balanced")


def _blamed(sides):
    """The grains the default limits blame."""
    return agreement.contested_grains(sides, LIMITS.disagreement, LIMITS.disagreement_spread)


# a chain of grains 0–1–2–…–9 and a few cross links: every grain has 2–4 two-sided contacts
PAIRS = [(k, k + 1) for k in range(9)] + [(0, 2), (3, 5), (6, 8), (1, 4), (5, 7)]


def _with_wrong_grain(grain, wrong=0.2, typical=0.005):
    return np.array([wrong if grain in p else typical for p in PAIRS])


@pytest.mark.parametrize("grain", [1, 4, 5, 8])
def test_a_grain_that_disagrees_with_its_neighbours_is_blamed_and_only_it(grain):
    assert _blamed(_sides(PAIRS, _with_wrong_grain(grain))) == [grain]


def test_one_contested_contact_blames_neither_grain():
    disagreement = np.full(len(PAIRS), 0.005)
    disagreement[3] = 0.3  # which side is wrong, nothing tells
    assert _blamed(_sides(PAIRS, disagreement)) == []


def test_two_wrong_grains_are_both_blamed_most_contested_first():
    disagreement = np.maximum(_with_wrong_grain(4, 0.3), _with_wrong_grain(8, 0.2))
    assert _blamed(_sides(PAIRS, disagreement)) == [4, 8]


def test_disagreements_within_the_floor_or_the_frames_spread_blame_nobody():
    # a frame the model describes badly: every contact 10-20 % apart, one grain's at 25 %
    rng = np.random.default_rng(1)
    spread = rng.uniform(0.1, 0.2, len(PAIRS))
    assert _blamed(_sides(PAIRS, np.maximum(spread, _with_wrong_grain(
        4, 0.25, 0.0)))) == []
    # a well described frame where one grain is 4 % off: within the floor
    assert _blamed(_sides(PAIRS, _with_wrong_grain(4, 0.04, 0.001))) == []
    # ... and 6 % off: beyond it
    assert _blamed(_sides(PAIRS, _with_wrong_grain(4, 0.06, 0.001))) == [4]


def test_near_zero_contacts_disagree_relative_to_the_frames_loads():
    sides = _sides(PAIRS, _with_wrong_grain(4, 1.0))  # 100 % apart, but …
    loads = np.where([4 in p for p in PAIRS], 1e-3, 1.0)  # … of a thousandth of the load
    sides["f_i"], sides["f_j"] = loads, loads
    assert _blamed(sides) == []


def test_a_contact_both_sides_fit_at_zero_agrees():
    sides = _sides(PAIRS, _with_wrong_grain(4, 0.2, 0.1))  # a frame whose sides differ by 10 %
    sides.loc[0, ["f_i", "f_j", "disagreement"]] = 0.0, 0.0, np.nan  # quality.two_sided's 0/0
    assert _blamed(sides) == []  # 20 % is within 3 × the frame's median


def test_too_few_two_sided_contacts_say_nothing():
    assert _blamed(_sides(PAIRS[:4], [0.5, 0.5, 0.005, 0.005])) == []


def _mismatch_frame(n_grains, effects):
    """``pipelines/bench_mismatch.py``'s frame of ``n_grains`` walled disks (seed 0) drawn
    with ``effects``: (frame, true contacts, scene)."""
    from photoforce.camera import Camera
    from photoforce.config import Scene, SizeClass
    from photoforce.mismatch import render_mismatch
    from photoforce.packing import jammed_packing, packing_to_scene

    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, friction=0.5, blur_px=0.7,
                  walls=True, size_classes=(SizeClass("small", 30.0), SizeClass("large", 42.0)))
    pack = jammed_packing(n_grains, 1e-3, friction=0.5, walls=True, seed=0)
    grains, contacts, info = packing_to_scene(pack, radius_px_small=30.0, meters_per_pixel=1e-4,
                                              fringe_value=200.0, mean_fringes=1.5)
    frame = render_mismatch(grains, contacts, scene, (info["height_px"], info["width_px"]),
                            effects, Camera(), seed=0)
    return frame, contacts, scene


def _loaded_errors(frame, contacts, scene):
    from photoforce import truth

    g, c = solve_frame(frame.fringe / 255.0, frame.grains, contacts.assign(valid=True), scene,
                       saturated=frame.fringe == 255)
    table = truth.compare_forces(g, c, frame.grains, contacts)
    return g, table[(table["load"] > 0.1) & table["solved"]]


ALL_EFFECTS = Effects(gamma=2.2, bandwidth=0.05, leak=0.03, illumination=0.2, contact_width=4.0,
                      residual=0.2, psf="defocus", jpeg=85)


@pytest.mark.parametrize("n_grains, effects, wrong, off", [
    (12, ALL_EFFECTS, 7, 0.09),  # a rescued five-contact fit: contacts 9.6 and 13.5 % off
    (24, Effects(gamma=2.2), 18, 0.1),  # misfit 0.047 of the gain, both contacts 15 % off
])
def test_a_wrong_fit_that_fits_its_pixels_is_caught_by_its_neighbours(n_grains, effects, wrong,
                                                                        off, monkeypatch):
    """The "all of them" frame and the γ 2.2 frame: one grain's fit passes the frame's
    limit with contacts far off while its neighbours' fits of them are within 1–3 %."""
    frame, contacts, scene = _mismatch_frame(n_grains, effects)
    grains, loaded = _loaded_errors(frame, contacts, scene)
    flagged = grains.loc[grains["flag"].str.contains("disagrees"), "id"].tolist()
    assert flagged == [wrong]
    assert loaded["error"].max() < 0.05  # its contacts taken from the neighbours' fits
    monkeypatch.setattr(agreement, "contested_grains", lambda sides, *limits: [])
    grains, loaded = _loaded_errors(frame, contacts, scene)
    assert grains.loc[wrong, "solved"] and grains.loc[wrong, "misfit"] < 0.05  # fits its pixels
    assert (loaded["error"] > off).sum() >= 2  # … with forces that far off
