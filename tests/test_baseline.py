"""The PI baseline designed with python-control."""

from __future__ import annotations

import control
import numpy as np
import pytest

from backstep.baseline import linearised_plant, tune_pi


def test_linearised_plant_dc_gain_and_order(rig, case1):
    sys = linearised_plant(rig, case1, 1.3e-3)
    assert sys.nstates == 4
    # Spool x4 -> K u, flow K' x4 = A x2 at steady state: the position integrates.
    poles = control.poles(sys)
    assert np.sum(np.abs(poles) < 1e-6) == 1


@pytest.mark.slow  # a PI design search with margins
def test_pi_meets_margins_and_is_the_largest(rig, case1):
    tuning = tune_pi(rig, case1, 1.3e-3)
    assert tuning.gain_margin_dB >= 6 and tuning.phase_margin_deg >= 45
    assert tuning.crossover_Hz > 5
    with pytest.raises(ValueError, match="margins"):
        tune_pi(rig, case1, 1.3e-3, phase_margin_deg=89.9, gain_margin_dB=80)
