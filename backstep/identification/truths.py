"""Rigs whose every hydraulic value is moved off the paper preset: known truths.

Identification is measured against them (tests, ``bench/bench_identify.py``, the notebook
and the docs): a log is simulated on such a rig's load-pressure validation plant and
identified starting from the paper preset. ``"A"`` moves each value one way, ``"B"`` the
other, by 3-20 %; V_t moves too, so beta_e is compared as beta_e V_t_rig / V_t_true (the
identifiable beta_e / V_t).

Examples
--------
>>> rig = off_preset_rig("A")
>>> round(rig.valve.true_natural_frequency_Hz), rig.name
(220, 'off-preset-A')
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from backstep.rig import Rig, paper_rig

__all__ = ["off_preset_rig", "truth_values"]

_FACTORS: dict[str, dict[str, float]] = {
    "A": {"mass_kg": 1.12, "damping_N_s_per_m": 0.86, "area_m2": 1.03, "total_volume_m3": 1.10,
          "bulk_modulus_Pa": 0.82, "flow_gain_m3_per_s": 1.08, "valve_gain_per_V": 0.93,
          "valve_natural_frequency_Hz": 0.88, "valve_damping_ratio": 0.875,
          "supply_pressure_Pa": 0.90, "leakage_m3_per_s_Pa": 1.55, "coulomb_friction_N": 1.6},
    "B": {"mass_kg": 0.88, "damping_N_s_per_m": 1.16, "area_m2": 0.97, "total_volume_m3": 0.92,
          "bulk_modulus_Pa": 1.15, "flow_gain_m3_per_s": 0.93, "valve_gain_per_V": 1.08,
          "valve_natural_frequency_Hz": 1.10, "valve_damping_ratio": 1.12,
          "supply_pressure_Pa": 1.08, "leakage_m3_per_s_Pa": 0.7, "coulomb_friction_N": 0.7},
}


def off_preset_rig(which: Literal["A", "B"]) -> Rig:
    """The paper rig with every hydraulic value scaled by the factors of ``which``."""
    if which not in _FACTORS:
        raise ValueError(f"which must be 'A' or 'B', got {which!r}")
    base = paper_rig()
    changes = {}
    for name, factor in _FACTORS[which].items():
        value = base.value(name)
        assert value is not None
        changes[name] = value * factor
    rig = base.with_parameters(**changes)
    return dataclasses.replace(rig, name=f"off-preset-{which}", notes={})


def truth_values(truth: Rig, start: Rig) -> dict[str, float]:
    """What identification should find on the truth's load-pressure plant: its values, with
    beta_e for ``start``'s V_t (beta_e and V_t enter only as beta_e / V_t), and no null bias
    or flow-gain asymmetry (that plant has neither)."""
    from backstep.identification.model import IDENTIFIED_NAMES, rig_value

    out = {}
    for name in IDENTIFIED_NAMES:
        value = rig_value(truth, name)
        out[name] = 0.0 if value is None else value
    out["bulk_modulus_Pa"] *= start.actuator.total_volume_m3 / truth.actuator.total_volume_m3
    return out
