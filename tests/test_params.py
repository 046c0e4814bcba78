"""Parameters: Table 1 values, provenance, units and bad-input errors."""

import math

import pytest

from ehopt.model.families.rotary_params import Params, params_from_mapping, parse_assignment
from ehopt.model.paramset import ParameterError
from ehopt.model.presets import list_presets, load_preset

TABLE1 = {
    "tau": 2.3e-3,
    "Ka": -1.0,
    "Kx": -1.36e-4,
    "Vc": 20.5e-6,
    "Vm": 0.716e-6,
    "Le": 2.8e-11,
    "Kh": 1.4e9,
    "B": 2.95e-3,
    "J": 3.4e-3,
    "Tc": 0.225,
    "Kt": 0.026,
    "Ks": 3.44,
    "n": 7.5,
}


def _preset_mapping() -> dict:
    p = load_preset("paper")
    return {
        row["name"]: {"value": row["value"], "unit": row["unit"], "source": row["source"]}
        for row in p.table()
    }


def test_paper_preset_is_table1_with_provenance():
    p = load_preset("paper")
    for name, value in TABLE1.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-12), name
        assert p.provenance[name].kind == "table1"
    assert p.Ps == pytest.approx(70e5)  # 70 bar in the TOML, converted to Pa
    assert p.provenance["Ps"].kind == "text"
    assert (p.beta, p.u_max) == (0.0, 1.0)
    for name in ("beta", "u_max"):
        assert p.provenance[name].kind == "assumption"
        assert p.provenance[name].note  # the one-line reason
    assert "paper" in list_presets()
    assert "operating_points" not in list_presets()  # other shipped TOML is not a preset


def test_canonical_names_and_vector_order():
    names = Params.names()
    assert names == (
        "tau", "Ka", "Kx", "Vc", "Vm", "Le", "Kh", "B", "J", "Tc", "Kt", "Ks", "n", "Ps",
        "beta", "u_max",
    )  # fmt: skip
    p = load_preset()
    assert list(p.to_vector()) == [getattr(p, n) for n in names]
    assert all(Params.unit(n) for n in names)


def test_breakaway_voltage_matches_issue_value():
    # |Vx| > Tc*Le/(Vm*|Kx|) ~ 0.065 V is needed to start the motor from rest.
    assert load_preset().breakaway_voltage == pytest.approx(0.0647, abs=5e-4)


def test_with_changes_value_and_marks_user_source():
    p = load_preset().with_(Tc=0.1, u_max=2.0)
    assert (p.Tc, p.u_max) == (0.1, 2.0)
    assert p.provenance["Tc"].kind == "user"
    assert p.provenance["Kh"].kind == "table1"
    with pytest.raises(ParameterError, match="unknown parameter name 'Tf'"):
        load_preset().with_(Tf=0.1)


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("tau", 0.0, "tau = 0.0 s must be positive"),
        ("J", -1.0, "J = -1.0 kg m\\^2 must be positive"),
        ("u_max", 0.0, "u_max = 0.0 V must be positive"),
        ("Le", -1e-12, "Le = -1e-12 .* must be nonnegative"),
        ("Tc", -0.1, "Tc = -0.1 N m must be nonnegative"),
        ("beta", -0.01, "beta = -0.01 V must be nonnegative"),
        ("Kx", 0.0, "Kx = 0.0 .* must be nonzero"),
        ("Kh", math.nan, "Kh = nan is not finite"),
        ("Ps", math.inf, "Ps = inf is not finite"),
    ],
)
def test_bad_values_name_field_and_value(name, value, match):
    with pytest.raises(ParameterError, match=match):
        load_preset().with_(**{name: value})


def test_deadband_must_be_below_saturation():
    with pytest.raises(ParameterError, match="beta = 1.5 V must be below u_max = 1.0 V"):
        load_preset().with_(beta=1.5)


def test_non_number_rejected():
    with pytest.raises(ParameterError, match="Tc = 'x' is not a number"):
        load_preset().with_(Tc="x")
    with pytest.raises(ParameterError, match="Tc = True is not a number"):
        load_preset().with_(Tc=True)


def test_toml_units_converted_or_rejected():
    data = _preset_mapping()
    data["Ps"] = {"value": 7.0, "unit": "MPa"}
    assert params_from_mapping(data).Ps == pytest.approx(7e6)
    data["Ps"] = {"value": 70.0, "unit": "psi"}
    with pytest.raises(ParameterError, match=r"\[Ps\]: unit 'psi' not accepted"):
        params_from_mapping(data, "my.toml")
    data = _preset_mapping()
    data["tau"] = {"value": 2.3, "unit": "ms"}
    assert params_from_mapping(data).tau == pytest.approx(2.3e-3)


def test_toml_structure_errors(tmp_path):
    data = _preset_mapping()
    del data["J"]
    with pytest.raises(ParameterError, match=r"missing parameter\(s\) \['J'\]"):
        params_from_mapping(data)
    data = _preset_mapping()
    data["Jm"] = {"value": 1.0, "unit": "kg m^2"}
    with pytest.raises(ParameterError, match="unknown parameter name 'Jm'"):
        params_from_mapping(data)
    data = _preset_mapping()
    data["J"]["colour"] = "red"
    with pytest.raises(ParameterError, match=r"\[J\]: unknown key\(s\) \['colour'\]"):
        params_from_mapping(data)
    data = _preset_mapping()
    data["J"]["source"] = "guess"
    with pytest.raises(ParameterError, match="source 'guess'"):
        params_from_mapping(data)
    bad = tmp_path / "bad.toml"
    bad.write_text("[tau\nvalue = 1")
    with pytest.raises(ParameterError, match="invalid TOML"):
        load_preset(bad)
    with pytest.raises(ParameterError, match="does not exist"):
        load_preset(tmp_path / "missing.toml")
    with pytest.raises(ParameterError, match="unknown preset 'nope'"):
        load_preset("nope")


def test_preset_file_round_trip(tmp_path):
    path = tmp_path / "hot.toml"
    lines = []
    for row in load_preset().table():
        value = 0.9e9 if row["name"] == "Kh" else row["value"]
        lines += [f"[{row['name']}]", f"value = {value!r}", f'unit = "{row["unit"]}"', ""]
    path.write_text("\n".join(lines))
    p = load_preset(path)
    assert p.Kh == 0.9e9
    assert p.provenance["Kh"].kind == "user"  # no source given -> user


def test_parse_assignment():
    assert parse_assignment("u_max=2.5") == ("u_max", 2.5)
    with pytest.raises(ParameterError, match="expected name=value"):
        parse_assignment("u_max")
    with pytest.raises(ParameterError, match="value 'abc' of Tc is not a number"):
        parse_assignment("Tc=abc")
    with pytest.raises(ParameterError, match="unknown parameter name 'foo'"):
        parse_assignment("foo=1")
    with pytest.raises(ParameterError, match="tau = -1.0 s must be positive"):
        parse_assignment("tau=-1")
