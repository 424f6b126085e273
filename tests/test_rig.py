"""Rig parameters: validation, the paper preset's stated numbers, Eq. 5 coefficients."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from backstep.rig import (
    PARAMETER_NAMES,
    Actuator,
    Fluid,
    GPM_m3_per_s,
    Limits,
    Rig,
    Sensors,
    Servovalve,
    coefficients,
    paper_rig,
    parameter_symbol,
)


def test_paper_rig_reproduces_stated_numbers(rig):
    assert rig.actuator.area_m2 == pytest.approx(0.56 * 0.0254**2)
    assert rig.max_force_N == pytest.approx(1680 * 4.4482216, rel=1e-6)
    assert rig.no_load_velocity_m_per_s == pytest.approx(2.34)
    assert rig.limits.sample_rate_Hz == 5000.0
    # The valve is much faster than the 30 Hz test and slower than the oil column.
    corner_Hz = 1 / (2 * np.pi * rig.valve.time_constant_s)
    assert 100 < corner_Hz < rig.hydraulic_natural_frequency_Hz
    # The paper's 0.8-1.8 V sine lies inside the stroke.
    assert 1.8 / rig.sensors.displacement_V_per_m < rig.actuator.stroke_m / 2
    assert set(rig.notes) >= {"mass_kg", "bulk_modulus_Pa", "displacement_V_per_m"}
    # The 7.5 gpm rating (at 1,000 psi valve drop) scaled to the 3,000 psi supply agrees
    # with the stated 2.34 m/s: the chosen flow gain is consistent with both.
    rated = 7.5 * GPM_m3_per_s * np.sqrt(rig.supply_pressure_Pa / (1000 * 6894.757))
    assert rig.valve.flow_gain_m3_per_s == pytest.approx(rated, rel=0.05)


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (Actuator, {"mass_kg": 0.0, "damping_N_s_per_m": 1, "area_m2": 1, "total_volume_m3": 1,
                    "stroke_m": 1}, "mass_kg"),
        (Actuator, {"mass_kg": 1.0, "damping_N_s_per_m": -1, "area_m2": 1, "total_volume_m3": 1,
                    "stroke_m": 1}, "damping_N_s_per_m"),
        (Actuator, {"mass_kg": 1.0, "damping_N_s_per_m": 1, "area_m2": 1, "total_volume_m3": -2,
                    "stroke_m": 1}, "total_volume_m3"),
        (Servovalve, {"flow_gain_m3_per_s": 1, "time_constant_s": 0, "amplifier_gain_per_V": 1},
         "time_constant_s"),
        (Fluid, {"bulk_modulus_Pa": float("nan"), "supply_pressure_Pa": 1}, "bulk_modulus_Pa"),
        (Sensors, {"displacement_V_per_m": 1, "force_V_per_N": 0}, "force_V_per_N"),
        (Limits, {"u_max_V": 0, "sample_rate_Hz": 5000}, "u_max_V"),
    ],
)
def test_invalid_values_name_the_field(cls, kwargs, field):
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)


def test_coefficients_numeric_and_symbolic_agree(rig):
    p = rig.parameter_vector()
    num = coefficients(p)
    ps = parameter_symbol()
    sym = coefficients(ps)
    f = ca.Function("a", [ps], [ca.vertcat(*sym.values())])
    np.testing.assert_allclose(np.asarray(f(p)).ravel(), list(num.values()), rtol=1e-15)
    M, b, A, Vt, beta, Kq, tau, K = p
    assert num["a4"] == pytest.approx(4 * beta * A / Vt)
    assert num["a7"] == pytest.approx(K / tau)


def test_round_trip_and_with_parameters(rig):
    again = Rig.from_dict(rig.to_dict())
    assert again == dataclasses.replace(rig, notes={})
    heavier = rig.with_parameters(mass_kg=3.0, bulk_modulus_Pa=0.8e9)
    assert heavier.parameter_vector()[PARAMETER_NAMES.index("mass_kg")] == 3.0
    assert heavier.fluid.bulk_modulus_Pa == 0.8e9
    with pytest.raises(ValueError, match="unknown plant parameter"):
        rig.with_parameters(mass=3.0)
    with pytest.raises(ValueError, match="rig: .*missing"):
        Rig.from_dict({"actuator": {}})
    assert paper_rig() == rig


def test_named_parameters_friction_leakage_and_standard_errors(rig):
    from backstep.rig import RIG_PARAMETERS

    assert rig.value("coulomb_friction_N") == 5.0
    assert rig.value("supply_pressure_Pa") == rig.supply_pressure_Pa
    np.testing.assert_array_equal(rig.values(PARAMETER_NAMES), rig.parameter_vector())
    changed = rig.with_parameters(coulomb_friction_N=7.0, supply_pressure_Pa=1e7)
    assert changed.actuator.coulomb_friction_N == 7.0 and changed.fluid.supply_pressure_Pa == 1e7
    unknown = dataclasses.replace(rig, actuator=dataclasses.replace(rig.actuator,
                                                                    coulomb_friction_N=None))
    assert unknown.value("coulomb_friction_N") is None
    with pytest.raises(ValueError, match="coulomb_friction_N .* is not given"):
        unknown.values(("mass_kg", "coulomb_friction_N"))
    # Unknown friction is left out of the file and comes back unknown.
    assert "coulomb_friction_N" not in unknown.to_dict()["actuator"]
    assert Rig.from_dict(unknown.to_dict()).actuator.coulomb_friction_N is None
    identified = dataclasses.replace(rig, standard_errors={"mass_kg": 0.05})
    assert Rig.from_dict(identified.to_dict()).standard_errors == {"mass_kg": 0.05}
    with pytest.raises(ValueError, match="standard_errors: unknown parameter 'mass'"):
        dataclasses.replace(rig, standard_errors={"mass": 0.05})
    with pytest.raises(ValueError, match="standard_errors.mass_kg"):
        dataclasses.replace(rig, standard_errors={"mass_kg": -1.0})
    with pytest.raises(ValueError, match="actuator.colour: unknown field"):
        Rig.from_dict({**rig.to_dict(), "actuator": {**rig.to_dict()["actuator"], "colour": 1}})
    with pytest.raises(ValueError, match="coulomb_friction_N"):
        dataclasses.replace(rig.actuator, coulomb_friction_N=-1.0)
    assert set(PARAMETER_NAMES) < set(RIG_PARAMETERS)


def test_frame_stiffness_and_extensometer(rig):
    import tomllib

    import tomli_w

    # The preset's frame is stiffer than the oil column (~10 MN/m) and given with a reason.
    k_h = 4 * rig.fluid.bulk_modulus_Pa * rig.actuator.area_m2**2 / rig.actuator.total_volume_m3
    assert rig.value("frame_stiffness_N_per_m") == 50e6 > 4 * k_h
    assert "frame_stiffness_N_per_m" in rig.notes and "extensometer" in rig.notes
    s = rig.sensors
    assert s.has_extensometer and rig.value("extensometer_gauge_length_m") == 0.025
    assert s.strain_quantum_m_per_m == pytest.approx(2 * 0.02 / 2**16)
    common = dataclasses.replace(s, extensometer_adc_bits=None)
    assert common.strain_quantum_m_per_m == pytest.approx(s.adc_step_V * 0.02 / 10)
    # TOML round trip, and an old rig file without them loads with both unknown.
    again = Rig.from_dict(tomllib.loads(tomli_w.dumps(rig.to_dict())))
    assert again == dataclasses.replace(rig, notes={})
    old = rig.to_dict()
    del old["actuator"]["frame_stiffness_N_per_m"]
    for k in ("extensometer_gauge_length_m", "extensometer_range_m_per_m",
              "strain_noise_m_per_m", "extensometer_adc_bits"):
        del old["sensors"][k]
    loaded = Rig.from_dict(old)
    assert loaded.value("frame_stiffness_N_per_m") is None
    assert not loaded.sensors.has_extensometer
    with pytest.raises(ValueError, match="frame_stiffness_N_per_m .* is not given"):
        loaded.values(("frame_stiffness_N_per_m",))
    with pytest.raises(ValueError, match="no extensometer"):
        _ = loaded.sensors.strain_quantum_m_per_m
    # A unit slip (N/mm for N/m) is refused with the range; so is a non-positive value.
    with pytest.raises(ValueError, match="frame_stiffness_N_per_m = 50 N/m is outside"):
        rig.with_parameters(frame_stiffness_N_per_m=50.0)
    with pytest.raises(ValueError, match="actuator.frame_stiffness_N_per_m must be a positive"):
        Rig.from_dict({**old, "actuator": {**old["actuator"], "frame_stiffness_N_per_m": 0.0}})
    with pytest.raises(ValueError, match="extensometer_gauge_length_m = 25 m is outside"):
        rig.with_parameters(extensometer_gauge_length_m=25.0)
    with pytest.raises(ValueError, match="extensometer_range_m_per_m = 2 m/m is outside"):
        dataclasses.replace(s, extensometer_range_m_per_m=2.0)
    with pytest.raises(ValueError, match="given together"):
        dataclasses.replace(s, extensometer_range_m_per_m=None)
    with pytest.raises(ValueError, match="extensometer_adc_bits"):
        dataclasses.replace(s, extensometer_adc_bits=12.5)
    with pytest.raises(ValueError, match="strain_noise_m_per_m"):
        dataclasses.replace(s, strain_noise_m_per_m=-1e-6)
    assert dataclasses.replace(s, extensometer_adc_bits=12.0).extensometer_adc_bits == 12
