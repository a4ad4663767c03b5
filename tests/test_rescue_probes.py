"""A frame gives up the rescue only when it fails on every probe (issue 15: failed fits
bounded in cost, without refusing grains the rescue fits).

The calibration rescues its poor fits only where the rescue works on the first
:data:`~photoforce.solve.frame.RESCUE_PROBES` of them; otherwise the frame runs without
the rescue. With one probe, a noise-free 24-disk frame (pepe's renderer in the peer
race) ran without it because its most-fringed grain could not be rescued, and a grain
that the rescue fits exactly was refused. Where the probes fail under the first model (no
terms) and the calibration then selects terms, the probes are tried again under the
frame's model: on the race's model-mismatch frames no rescue could succeed without the
leak, bandwidth and illumination terms. Known answers: a stand-in job whose fits are
poor without the rescue and, with it, exact for chosen grains (under chosen models).
"""

import dataclasses

import numpy as np
import pytest

from photoforce.solve import frame as solve_frame_module
from photoforce.solve.job import FrameModel
from photoforce.solve.options import solve_options
from photoforce.solve.photometry import Photometry
from photoforce.solve.result import GrainFit


def _fit(misfit: float) -> GrainFit:
    one = np.ones(2)
    return GrainFit(one, 0 * one, one, one, misfit=misfit, gain=1.0, background=0.0,
                    cost=misfit**2 * 1000, theta=np.ones(4), converged=True)


class _Job:
    """Grains 0…n−1; every fit is poor (misfit 0.5) unless rescued where ``rescuable``
    (with ``needs_terms``: only under a model with terms)."""

    def __init__(self, rescuable, needs_terms=False):
        self.rescuable, self.rescued, self.needs_terms = set(rescuable), [], needs_terms

    def tasks(self, which, model, options, starts=None):
        return [(int(g), options.rescue_rounds, bool(model.photometry.terms)) for g in which]

    def fit(self, tasks, progress=None):
        out = []
        for g, rescue, terms in tasks:
            if rescue:
                self.rescued.append(g)
            works = rescue and g in self.rescuable and (terms or not self.needs_terms)
            out.append(_fit(0.001 if works else 0.5))
        return out


def _calibrate(job, n=6):
    opts = solve_options("balanced")
    quick = dataclasses.replace(opts, rescue_rounds=0)
    cal = solve_frame_module._Calibrator(job, np.arange(n), quick, quick, sigma=0.002)
    return cal, cal.fit(FrameModel(), opts)


@pytest.mark.parametrize("first_good", [0, 1, 2])
def test_the_rescue_runs_when_any_probe_is_rescued(first_good):
    job = _Job(rescuable=range(first_good, 6))
    cal, fits = _calibrate(job)
    assert cal.rescued is True
    assert sorted(set(job.rescued)) == list(range(6))  # every poor fit was rescued
    assert [f.misfit for f in fits[first_good:]] == [0.001] * (6 - first_good)


def test_a_frame_whose_probes_all_fail_gives_the_rescue_up_after_them():
    job = _Job(rescuable=[4, 5])  # the rescue would work, but on none of the probes
    cal, fits = _calibrate(job)
    assert cal.rescued is False
    assert job.rescued == list(range(solve_frame_module.RESCUE_PROBES))  # cost: the probes
    assert all(f.misfit == 0.5 for f in fits)


def test_probes_that_failed_under_the_first_model_are_tried_again_under_the_frames():
    job = _Job(rescuable=range(6), needs_terms=True)
    cal, fits = _calibrate(job)
    assert cal.rescued is False  # no rescue works under the first model (no terms)
    described = FrameModel(photometry=Photometry(leak=0.02, terms=("leak",)))
    assert cal.reprobe(described, fits, solve_options("balanced")) is True
    none_works = _Job(rescuable=[], needs_terms=True)
    cal, fits = _calibrate(none_works)
    assert cal.reprobe(described, fits, solve_options("balanced")) is False
    assert none_works.rescued == 2 * list(range(solve_frame_module.RESCUE_PROBES))


@pytest.fixture(scope="module")
def mismatch_frame():
    """The peer race's third frame (24 walled disks, 2.5 fringes mean) drawn by the
    model-mismatch renderer with the race's mix of departures, normalised as there."""
    from photoforce.camera import Camera
    from photoforce.config import Scene, SizeClass
    from photoforce.contacts import find_contacts
    from photoforce.mismatch import Effects, render_mismatch
    from photoforce.packing import jammed_packing, packing_to_scene

    pack = jammed_packing(24, 1e-3, friction=0.5, walls=True, seed=2)
    grains, contacts, info = packing_to_scene(pack, radius_px_small=30.0, meters_per_pixel=1e-4,
                                              fringe_value=200.0, mean_fringes=2.5)
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, friction=0.5, blur_px=0.7,
                  walls=True, size_classes=(SizeClass("small", 30.0), SizeClass("large", 42.0)))
    camera = Camera()
    mix = Effects(bandwidth=0.03, leak=0.02, illumination=0.1, contact_width=3.0, residual=0.1,
                  psf="defocus", jpeg=90)
    out = render_mismatch(grains, contacts, scene, (info["height_px"], info["width_px"]), mix,
                          camera=camera, seed=2)
    image = (out.fringe / camera.full_scale - camera.background) / camera.gain
    found = find_contacts(grains, image, scene, walls=dict(info["walls_px"]))
    return image, grains, contacts, found, scene


def _race_errors(frame):
    from photoforce import solve, truth

    image, grains, contacts, found, scene = frame
    g, c = solve.solve_frame(image, grains, found, scene,
                             options=solve.solve_options("balanced", radius_range=0.0))
    table = truth.compare_forces(g, c, grains, contacts)
    return table[(table["i"] == 2) & (table["load"] > 0.1)]


def test_a_grain_with_a_spurious_contact_is_rescued_under_the_frames_terms(mismatch_frame,
                                                                           monkeypatch):
    """Grain 2 of that frame has a touching neighbour without load among its contacts: the
    gradient-map start goes wrong (its map cost 10× the right loads'), the rescue fits it
    exactly, but the probes had failed under the first model and the frame ran without."""
    rows = _race_errors(mismatch_frame)
    assert len(rows) == 4 and rows["solved"].all() and rows["error"].max() < 0.03
    monkeypatch.setattr(solve_frame_module._Calibrator, "reprobe", lambda *a: False)
    without = _race_errors(mismatch_frame)  # its wall contact and one more lost
    assert (~without["solved"]).sum() >= 2


class _StiffJob:
    """Grains 0…n−1 whose quick fits are ``unresolved`` (a stiff frame) except ``good``."""

    def __init__(self, good):
        self.good, self.fitted = set(good), []

    def tasks(self, which, model, options, starts=None):
        return [int(g) for g in which]

    def fit(self, tasks, progress=None):
        self.fitted += tasks
        return [_fit(0.01) if g in self.good else
                dataclasses.replace(_fit(0.01), flag="poor_fit,unresolved") for g in tasks]


def _resolved(job, n_grains=40, count=5):
    opts = solve_options("balanced")
    cal = solve_frame_module._Calibrator(job, np.arange(count), opts, opts)
    fits = job.fit(job.tasks(np.arange(count), None, opts))
    return cal, cal.resolved(FrameModel(), fits, np.arange(count, n_grains))


def test_a_stiff_calibration_takes_spares_until_it_can_fit_the_radius_offset():
    """The next grains by G² of a stiff frame are stiff too: after RESOLVE_ROUNDS rounds
    the calibration goes on drawing spares while fewer than MIN_RADIUS_GRAINS fits are
    trusted (two were left on an 8-fringe frictional frame: no radius offset, 0.9 % force error)."""
    from photoforce.solve.calibrate import MIN_RADIUS_GRAINS

    deep = [24, 29, 33]  # beyond 5 + 3 rounds × 5 spares
    cal, fits = _resolved(_StiffJob(good=deep))
    assert sorted(cal.order.tolist()) == deep and len(fits) == MIN_RADIUS_GRAINS
    # enough trusted early: no more rounds than RESOLVE_ROUNDS
    job = _StiffJob(good=[0, 1, 2, 3])
    cal, fits = _resolved(job)
    assert len(job.fitted) == 5 + solve_frame_module.RESOLVE_ROUNDS * 1
    assert sorted(cal.order.tolist()) == [0, 1, 2, 3]
