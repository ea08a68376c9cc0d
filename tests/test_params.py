"""Parameters, presets and TOML loading: values of Table I and clear errors."""

import dataclasses

import pytest
from typer.testing import CliRunner

from pmsg_nmpc.cli import app
from pmsg_nmpc.params import (
    BusParams,
    MachineParams,
    ParameterError,
    bmw_i3,
    load_bus,
    load_machine,
)

GOOD = """
[machine]
L_d = 0.090e-3
L_q = 0.255e-3
lambda_m = 0.0385
r_s = 5.3e-3
poles = 12
i_peak = 400.0
n_max_rpm = 11400.0
t_max = 250.0
p_max = 125e3
"""


def test_bmw_i3_is_table_one():
    m = bmw_i3()
    assert (m.L_d, m.L_q, m.lambda_m, m.r_s) == (0.090e-3, 0.255e-3, 0.0385, 5.3e-3)
    assert (m.poles, m.pole_pairs, m.i_peak, m.n_max_rpm) == (12, 6, 400.0, 11400.0)
    assert (m.t_max, m.p_max) == (250.0, 125e3)


def test_bus_defaults_are_the_documented_assumptions():
    b = BusParams()
    assert (b.C, b.R, b.v_ref, b.v_min, b.v_max) == (1e-3, 10e3, 540.0, 420.0, 670.0)


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        bmw_i3().L_d = 1.0


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("L_d", 0.0, "positive"),
        ("L_q", -1e-3, "positive"),
        ("r_s", -1e-3, "non-negative"),
        ("poles", 11, "even"),
        ("poles", 0, "even"),
        ("poles", 12.0, "integer"),
        ("i_peak", "400", "number"),
        ("lambda_m", float("nan"), "finite"),
    ],
)
def test_bad_machine_parameter_names_field_and_value(field, value, words):
    kwargs = dataclasses.asdict(bmw_i3()) | {field: value}
    with pytest.raises(ParameterError) as err:
        MachineParams(**kwargs)
    assert field in str(err.value) and repr(value) in str(err.value) and words in str(err.value)


def test_zero_stator_resistance_is_allowed_for_the_ideal_machine():
    assert dataclasses.replace(bmw_i3(), r_s=0.0).r_s == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"), [({"C": 0.0}, "C"), ({"R": -5.0}, "R"), ({"v_ref": 700.0}, "v_ref")]
)
def test_bad_bus_parameter(kwargs, field):
    with pytest.raises(ParameterError, match=field):
        BusParams(**kwargs)


def test_load_machine_round_trip(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text(GOOD)
    assert load_machine(f) == bmw_i3()


def test_load_bus_defaults_when_table_absent(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text(GOOD + "\n[bus]\nC = 2e-3\n")
    assert load_bus(f) == BusParams(C=2e-3)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (GOOD + "L_x = 1.0\n", "unknown key(s) L_x"),
        (GOOD.replace("r_s = 5.3e-3\n", ""), "missing key(s) r_s"),
        (GOOD.replace("poles = 12", "poles = 11"), "poles = 11"),
        (GOOD.replace("poles = 12", "poles = 'twelve'"), "poles = 'twelve'"),
        (GOOD.replace("L_q = 0.255e-3", "L_q = 0.0"), "L_q = 0.0"),
        (GOOD.replace("= 400.0", "= -400.0"), "i_peak = -400.0"),
        ("[machine\n", "not valid TOML"),
        ("[bus]\nC = 1e-3\n", "no [machine] table"),
    ],
)
def test_bad_toml_gives_clear_error(tmp_path, text, words):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParameterError) as err:
        load_machine(f)
    assert words in str(err.value)


def test_cli_bad_machine_file_one_line_exit_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(GOOD.replace("poles = 12", "poles = 11"))
    res = CliRunner().invoke(
        app, ["optimal", "--speed-rpm", "7000", "--power-kw", "43.5", "--machine", str(f)]
    )
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "poles = 11" in lines[0] and "Traceback" not in res.output


def test_cli_missing_machine_file(tmp_path):
    res = CliRunner().invoke(
        app,
        ["optimal", "--speed-rpm", "7000", "--power-kw", "43.5", "--machine", "nope.toml"],
    )
    assert res.exit_code == 2 and "file not found" in res.stderr
