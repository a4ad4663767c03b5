"""Truth-free quality measures on tables whose answer is known."""

import numpy as np
import pandas as pd
import pytest

from photoforce import quality


def _contacts(own_i=(1.0, 0.1), own_j=(1.0, 0.1)):
    """Grain 0 between a wall and grain 1: a diametral pair of contacts on grain 0."""
    return pd.DataFrame({
        "contact_id": [0, 0, 1], "i": [0, 1, 0], "j": [1, 0, -1],
        "wall": ["", "", "left"], "beta": [0.0, np.pi, np.pi], "valid": [True] * 3,
        "solved": [True] * 3,
        "f_n": [1.0, 1.0, 1.0], "f_t": [0.1, 0.1, -0.1],
        "f_n_fit": [own_i[0], own_j[0], 1.0], "f_t_fit": [own_i[1], own_j[1], -0.1],
        "g2_i": [1.0, 1.0, np.nan],
    })


def test_two_sided_agreement_is_zero_when_both_fits_agree_and_says_how_far_otherwise():
    agree = quality.two_sided(_contacts())
    assert len(agree) == 1 and agree["disagreement"].iloc[0] == pytest.approx(0.0, abs=1e-15)
    apart = quality.two_sided(_contacts(own_j=(0.8, 0.1)))
    size_i, size_j = np.hypot(1.0, 0.1), np.hypot(0.8, 0.1)
    assert apart["disagreement"].iloc[0] == pytest.approx(0.2 / (0.5 * (size_i + size_j)))


def test_a_balanced_grain_has_no_net_force_or_torque():
    grains = pd.DataFrame({"id": [0, 1]})
    squeezed = _contacts(own_i=(1.0, 0.0)).assign(f_t_fit=[0.0, 0.0, 0.0])
    table = quality.own_imbalance(grains, squeezed).set_index("id")
    assert list(table.index) == [0]  # grain 1 has one contact: not judged
    assert table.loc[0, "net_force"] == pytest.approx(0.0, abs=1e-12)
    assert table.loc[0, "net_torque"] == pytest.approx(0.0, abs=1e-12)
    pushed = squeezed.assign(f_n_fit=[1.5, 1.0, 1.0])
    assert quality.own_imbalance(grains, pushed).set_index("id").loc[0, "net_force"] == (
        pytest.approx(0.5 / 2.5))
    # tangential forces of one sense on a diametral pair: balanced forces, net torque
    twisted = squeezed.assign(f_t_fit=[0.1, 0.0, 0.1])
    table = quality.own_imbalance(grains, twisted).set_index("id")
    assert table.loc[0, "net_force"] == pytest.approx(0.0, abs=1e-12)
    assert table.loc[0, "net_torque"] == pytest.approx(0.2 / 2.0)


def test_rank_agreement_follows_the_evidence():
    f = np.linspace(1, 2, 8)
    rows = pd.DataFrame({"solved": True, "f_n": f, "f_t": 0.0, "g2_i": f**2})
    assert quality.rank_agreement(rows) == pytest.approx(1.0)
    assert quality.rank_agreement(rows.assign(g2_i=-f)) == pytest.approx(-1.0)
    assert np.isnan(quality.rank_agreement(rows[:3]))
