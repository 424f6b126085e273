"""Control modes: names, channels, units and their misuse."""

from __future__ import annotations

import pytest

from backstep.modes import ControlMode, from_si, to_si, unit_scale


def test_modes_name_their_output_channel_and_units():
    rows = {m.name: (m.si_unit, m.measured_channel, m.n_measured, m.measured_output,
                     m.relative_degree_drop, m.parameter_names)
            for m in (ControlMode(), ControlMode("force"), ControlMode("force", "pressure"),
                      ControlMode("strain"))}
    assert rows == {
        "displacement": ("m", 0, 4, False, 0, ()),
        "force": ("N", 3, 4, True, 0, ()),
        "force-pressure": ("N", 1, 4, False, 2, ()),
        "strain": ("m/m", 4, 5, True, 0, ("extensometer_gauge_length_m",)),
    }
    for name in rows:
        assert ControlMode.parse(name).name == name
    assert ControlMode.parse("Force_Pressure") == ControlMode("force", "pressure")
    assert "load cell" in ControlMode("force").describe()


def test_units_convert_to_si_and_back():
    assert to_si("force", 0.8, "kN") == pytest.approx(800.0)
    assert to_si("strain", 0.1, "%") == pytest.approx(1e-3)
    assert to_si("strain", 1000, "ue") == pytest.approx(1e-3)
    assert to_si("displacement", 1.3, "mm") == pytest.approx(1.3e-3)
    assert from_si("strain", 1e-3, "ue") == pytest.approx(1000.0)
    assert ControlMode("strain").units == ("m/m", "%", "ue")
    assert ControlMode("force").default_unit == "N"


def test_misuse_names_the_field_and_the_allowed_values():
    with pytest.raises(ValueError, match="mode: expected one of displacement, force"):
        ControlMode.parse("torque")
    with pytest.raises(ValueError, match="mode: expected one of"):
        ControlMode("torque")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'pressure' is a force-control variant"):
        ControlMode("strain", "pressure")
    with pytest.raises(ValueError, match="force_sensor: expected 'load_cell' or 'pressure'"):
        ControlMode("force", "strain_gauge")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="units: 'mm' is not a unit of force control; allowed:"
                                         " N, kN"):
        unit_scale("force", "mm")
    with pytest.raises(ValueError, match="mode: expected one of"):
        unit_scale("speed", "m")


def test_the_quasi_static_chain_drops_two_states_for_force_and_strain_only():
    assert [ControlMode.parse(n).chain_drop(True) for n in
            ("displacement", "force", "force-pressure", "strain")] == [0, 2, 2, 2]
    assert [ControlMode.parse(n).chain_drop() for n in
            ("displacement", "force", "force-pressure", "strain")] == [0, 0, 2, 0]
