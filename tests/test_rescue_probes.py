"""A frame gives up the rescue only when it fails on every probe (issue 15: failed fits
bounded in cost, without refusing grains the rescue fits).

The calibration rescues its poor fits only where the rescue works on the first
:data:`~photoforce.solve.frame.RESCUE_PROBES` of them; otherwise the frame runs without
the rescue. With one probe, a noise-free 24-disk frame (pepe's renderer in the peer
race) ran without it because its most-fringed grain could not be rescued, and a grain
that the rescue fits exactly was refused. Known answers: a stand-in job whose fits are
poor without the rescue and, with it, exact for chosen grains.
"""

import dataclasses

import numpy as np
import pytest

from photoforce.solve import frame as solve_frame_module
from photoforce.solve.job import FrameModel
from photoforce.solve.options import solve_options
from photoforce.solve.result import GrainFit


def _fit(misfit: float) -> GrainFit:
    one = np.ones(2)
    return GrainFit(one, 0 * one, one, one, misfit=misfit, gain=1.0, background=0.0,
                    cost=misfit**2 * 1000, theta=np.ones(4), converged=True)


class _Job:
    """Grains 0…n−1; every fit is poor (misfit 0.5) unless rescued where ``rescuable``."""

    def __init__(self, rescuable):
        self.rescuable, self.rescued = set(rescuable), []

    def tasks(self, which, model, options, starts=None):
        return [(int(g), options.rescue_rounds) for g in which]

    def fit(self, tasks, progress=None):
        out = []
        for g, rescue in tasks:
            if rescue:
                self.rescued.append(g)
            out.append(_fit(0.001 if rescue and g in self.rescuable else 0.5))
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
