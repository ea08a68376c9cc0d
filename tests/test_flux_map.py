"""The saturated plant from a flux map file (plant/flux_map.py, ``[plant.saturation]
flux_map``).

Checked: the map plant against the algebraic plant it was tabulated from (the shipped
example map, every 25 A), on both models and with hot magnets; the reciprocity check
catches a planted non-symmetric map; bad files give one-line errors, and the command
line exits 2 with one; the capability search takes a map.

Tolerance of the plant comparisons: 1 mA. The bicubic spline of the fluxes at 25 A
spacing is within 3.3e-8 V·s of the model over the current circle, which is 0.35 mA
through the inverse inductances (3000 random points of the circle, measured); the
plants integrate the flux, so over a step sequence the currents stay within that
static error; 1 mA allows three times it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from importlib.resources import files

import numpy as np
import pytest
from typer.testing import CliRunner

from pmsg_nmpc import load_scenario
from pmsg_nmpc.cli import app
from pmsg_nmpc.params import BusParams, ParameterError, bmw_i3
from pmsg_nmpc.plant.flux_map import (
    COLUMNS,
    FluxMap,
    bmw_i3_fit_map,
    checked,
    read_flux_map,
    write_flux_map_csv,
)
from pmsg_nmpc.plant.saturation import (
    SaturatedAveragedPlant,
    SaturatedSwitchingPlant,
    SaturationParams,
    fluxes,
    max_deliverable_power_saturated,
)
from pmsg_nmpc.sim.build import make_plant

MAPS = files("pmsg_nmpc.sim") / "scenarios" / "maps"
SHIPPED = str(MAPS / "bmw_i3_fit.csv")
CASE1 = (files("pmsg_nmpc.sim") / "scenarios" / "case1.toml").read_text()
P = SaturationParams()
TOL_A = 1e-3


@pytest.fixture(scope="module")
def shipped() -> FluxMap:
    return read_flux_map(SHIPPED)


def steps(plant_a, plant_b, n_per_step: int, theta_moves: bool) -> float:
    """The largest current difference (A) of two plants over four duty steps about case
    1's first operating point (7000 rpm), both from the same state."""
    m = bmw_i3()
    omega = m.omega_r(7000.0)
    i_d, i_q = -62.0, -135.31
    psi_d, psi_q = fluxes(i_d, i_q, P)
    d_0 = (2.0 * (m.r_s * i_d - omega * psi_q) / 540.0, 2.0 * (m.r_s * i_q + omega * psi_d) / 540.0)
    x_a = x_b = np.array([540.0, i_d, i_q])
    theta, worst = 0.0, 0.0
    for dd, dq in ((0.0, 0.0), (-0.03, 0.0), (0.0, -0.04), (0.02, 0.03)):
        d = (d_0[0] + dd, d_0[1] + dq)
        for _ in range(n_per_step):
            x_a = plant_a.advance(x_a, d, theta, omega, lambda v: 80.0, 25e-6)
            x_b = plant_b.advance(x_b, d, theta, omega, lambda v: 80.0, 25e-6)
            worst = max(worst, float(np.abs(x_a[1:] - x_b[1:]).max()))
            if theta_moves:
                theta = (theta + omega * 25e-6) % (2 * math.pi)
    assert abs(x_a[1] - i_d) > 5.0 or abs(x_a[2] - i_q) > 5.0  # the steps moved the currents
    return worst


def test_the_shipped_map_is_the_fit_tabulated(shipped, tmp_path):
    # The example file is what studies/write_flux_map.py writes: the fit on the grid.
    again = tmp_path / "again.csv"
    write_flux_map_csv(again, bmw_i3_fit_map())
    regenerated = read_flux_map(again)
    np.testing.assert_array_equal(shipped.psi_d, regenerated.psi_d)
    np.testing.assert_array_equal(shipped.psi_q, regenerated.psi_q)
    assert "not from FEM" in (MAPS / "bmw_i3_fit.csv").read_text()
    assert shipped.psi_f == pytest.approx(P.psi_f, abs=1e-12)


def test_the_map_is_the_model_within_its_interpolation_error(shipped):
    for i_d, i_q in ((-62.0, -135.31), (-125.24, -181.58), (0.0, -400.0), (150.0, 300.0)):
        psi = fluxes(i_d, i_q, P)
        assert np.abs(np.subtract(shipped.flux(i_d, i_q), psi)).max() < 3.5e-8
        assert np.abs(np.subtract(shipped.currents(*psi), (i_d, i_q))).max() < TOL_A


def test_the_averaged_map_plant_is_the_algebraic_plant(shipped):
    m, bus = bmw_i3(), BusParams()
    a, b = SaturatedAveragedPlant(m, bus, shipped), SaturatedAveragedPlant(m, bus, P)
    assert steps(a, b, 200, theta_moves=False) < TOL_A


def test_the_switching_map_plant_is_the_algebraic_plant(shipped):
    m, bus = bmw_i3(), BusParams()
    a = SaturatedSwitchingPlant(m, bus, shipped, dead_time=2e-6)
    b = SaturatedSwitchingPlant(m, bus, P, dead_time=2e-6)
    assert steps(a, b, 40, theta_moves=True) < TOL_A


def test_hot_magnets_shift_the_map_as_they_change_the_model(tmp_path):
    # [plant.temperature] on a map: shifted along i_d until its no-load flux is the
    # remanence law's; the algebraic model at the same temperature (its psi_f) is the
    # plant it must then be.
    f = tmp_path / "hot.toml"
    f.write_text(
        CASE1 + f'\n[plant.saturation]\nflux_map = "{SHIPPED}"\n'
        "[plant.temperature]\nmagnet_C = 120.0\n"
    )
    sc = load_scenario(f)
    hot = sc.plant_magnetics
    assert isinstance(hot, FluxMap) and hot.psi_f == pytest.approx(0.0385 * 0.88, abs=1e-12)
    assert -60.0 < hot.i_d_shift < -40.0
    plant = make_plant(sc)
    assert isinstance(plant, SaturatedAveragedPlant) and plant.saturation is not None
    reference = SaturatedAveragedPlant(
        sc.plant_machine, sc.plant_bus, dataclasses.replace(P, psi_f=hot.psi_f)
    )
    assert steps(plant, reference, 100, theta_moves=False) < TOL_A


def test_the_scenario_reads_the_map_relative_to_its_file(tmp_path):
    folder = tmp_path / "maps"
    folder.mkdir()
    write_flux_map_csv(folder / "m.csv", bmw_i3_fit_map())
    f = tmp_path / "s.toml"
    f.write_text(CASE1 + '\n[plant.saturation]\nflux_map = "maps/m.csv"\n')
    assert isinstance(load_scenario(f).plant_saturation, FluxMap)
    switching = make_plant(load_scenario(f).with_options(model="switching"))
    assert isinstance(switching, SaturatedSwitchingPlant)
    assert isinstance(switching.saturation, FluxMap)
    f.write_text(CASE1 + '\n[plant.saturation]\nflux_map = "maps/m.csv"\na_dd = 0.0\n')
    with pytest.raises(ParameterError, match="flux_map with a_dd: a map replaces"):
        load_scenario(f)
    sc = load_scenario("faults/saturated_flux_map")
    assert isinstance(sc.plant_saturation, FluxMap)


def test_the_reciprocity_check_catches_a_planted_non_symmetric_map(shipped, caplog):
    # A term k i_q added to psi_d alone: dpsi_d/di_q - dpsi_q/di_d = k everywhere.
    share = checked(shipped).check_reciprocal()
    assert share < 1e-3  # the tabulated model: reciprocal to the spline's accuracy
    Q = shipped.i_q[None, :]

    def planted(k: float) -> FluxMap:
        return FluxMap(shipped.i_d, shipped.i_q, shipped.psi_d + k * Q, shipped.psi_q, "planted")

    with caplog.at_level(logging.WARNING, logger="pmsg_nmpc"):
        assert 0.05 < planted(8e-6).check_reciprocal() < 0.5
    assert "not reciprocal" in caplog.text
    with pytest.raises(ParameterError, match="not one machine's map"):
        planted(1e-4).check_reciprocal()


HEADER = ",".join(COLUMNS)


def _write(path, rows, header=HEADER):
    path.write_text("\n".join([header, *(",".join(map(str, r)) for r in rows)]) + "\n")


def _rows(m: FluxMap):
    return [
        [x, y, m.psi_d[k, j], m.psi_q[k, j]]
        for k, x in enumerate(m.i_d)
        for j, y in enumerate(m.i_q)
    ]


def test_bad_files_give_one_line_errors(shipped, tmp_path):
    rows = _rows(shipped)
    cases = []

    def case(pattern: str, content: list, header: str = HEADER) -> None:
        path = tmp_path / f"bad{len(cases)}.csv"
        _write(path, content, header)
        cases.append((pattern, path))

    case("missing column.s. psi_q_Vs", rows, header="i_d_A,i_q_A,psi_d_Vs")
    case("not a rectangular grid.*is missing", rows[:-1])
    case("appears 2 times", [*rows, rows[5]])
    nan = [list(r) for r in rows]
    nan[7][2] = float("nan")
    case("NaN", nan)
    text = [list(r) for r in rows]
    text[3][3] = "abc"
    case("'abc' is not a number", text)
    # psi_d falling with i_d over part of the map: not invertible
    falling = [[r[0], r[1], r[2] - 2e-4 * max(r[0], 0.0), r[3]] for r in rows]
    case("not invertible.*L_dd = -", falling)
    cases.append(("flux map not found", tmp_path / "none.csv"))
    other = tmp_path / "map.txt"
    other.write_text("x")
    cases.append(("a .csv or a .mat file", other))
    for pattern, path in cases:
        with pytest.raises(ParameterError, match=pattern) as error:
            read_flux_map(path)
        assert "\n" not in str(error.value)


def test_the_mat_layout_and_its_transpose(shipped, tmp_path):
    from scipy.io import savemat

    f = tmp_path / "m.mat"
    data = {"i_d_A": shipped.i_d, "i_q_A": shipped.i_q}
    savemat(f, data | {"psi_d_Vs": shipped.psi_d, "psi_q_Vs": shipped.psi_q})
    m = read_flux_map(f)
    np.testing.assert_array_equal(m.psi_q, shipped.psi_q)
    savemat(f, data | {"psi_d_Vs": shipped.psi_d.T, "psi_q_Vs": shipped.psi_q.T})
    with pytest.raises(ParameterError, match="transpose it"):
        read_flux_map(f)
    savemat(f, {"i_d_A": shipped.i_d, "psi_d_Vs": shipped.psi_d})
    with pytest.raises(ParameterError, match="missing variable.s. i_q_A, psi_q_Vs"):
        read_flux_map(f)


def test_a_grid_short_of_the_current_circle_is_refused(shipped, tmp_path):
    # i_d only up to 300 A: the 400 A circle needs i_d to +400 A (and with magnets at
    # 120 C, the map read 51 A lower, to -451 A: the shipped grid's -500 A covers it).
    keep = [r for r in _rows(shipped) if r[0] <= 300.0]
    _write(tmp_path / "short.csv", keep)
    f = tmp_path / "s.toml"
    f.write_text(CASE1 + '\n[plant.saturation]\nflux_map = "short.csv"\n')
    with pytest.raises(ParameterError, match="does not cover the current circle"):
        load_scenario(f)


def test_the_command_line_exits_2_with_one_line(tmp_path):
    _write(tmp_path / "bad.csv", [[0, 0, 0.0385, 0.0]], header="i_d_A,psi_d_Vs,psi_q_Vs")
    f = tmp_path / "s.toml"
    f.write_text(CASE1 + '\n[plant.saturation]\nflux_map = "bad.csv"\n')
    result = CliRunner().invoke(app, ["simulate", str(f), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "missing column(s) i_q_A" in lines[0], result.output


def test_the_capability_search_takes_a_map(shipped):
    # The largest deliverable power of the map against the model's at 7000 rpm and 540 V:
    # within 0.1 W of 142 kW (the map's interpolation error), at the same currents.
    m = bmw_i3()
    w = m.omega_r(7000.0)
    exact = max_deliverable_power_saturated(P, m.r_s, m.i_peak, w, 540.0)
    mapped = max_deliverable_power_saturated(shipped, m.r_s, m.i_peak, w, 540.0)
    assert mapped[0] == pytest.approx(exact[0], abs=0.1)
    np.testing.assert_allclose(mapped[1:], exact[1:], atol=0.01)


def test_the_current_jacobian_and_the_fluxes_beyond_the_inverse_map(shipped):
    # ∂i/∂ψ against central differences of the plants' i(ψ) (steps of 1e-6 V·s: the
    # inverse map's own error, 4e-6 A, is smooth; 1 % allows its derivative's error).
    psi = fluxes(-93.59, -174.92, P)
    jac = shipped.current_jacobian(*psi)
    h = 1e-6
    for k in range(2):
        up, down = list(psi), list(psi)
        up[k] += h
        down[k] -= h
        column = np.subtract(shipped.currents(*up), shipped.currents(*down)) / (2 * h)
        np.testing.assert_allclose(column, jac[:, k], rtol=1e-2, atol=1e-2 * np.abs(jac).max())
    # a flux beyond every flux of the grid: Newton on the map (its edge extended)
    beyond = (0.0, 1.2 * float(shipped.psi_q.max()))
    i = shipped.currents(*beyond)
    assert i[1] > shipped.i_q[-1]
    np.testing.assert_allclose(shipped.flux(*i), beyond, atol=1e-12)


def test_a_scenario_with_a_map_pickles(tmp_path):
    # Sweeps send scenarios to their workers by pickle.
    import pickle

    f = tmp_path / "s.toml"
    f.write_text(CASE1 + f'\n[plant.saturation]\nflux_map = "{SHIPPED}"\n')
    sc = load_scenario(f)
    make_plant(sc).advance(np.array([540.0, -62.0, -135.3]), (0.1, 0.9), 0.0, 4398.0,
                           lambda v: 80.0, 25e-6)  # fmt: skip
    again = pickle.loads(pickle.dumps(sc))
    assert isinstance(again.plant_saturation, FluxMap)
    psi = fluxes(-62.0, -135.31, P)
    assert again.plant_saturation.currents(*psi) == sc.plant_saturation.currents(*psi)


def test_a_scenario_records_its_map_by_file_and_digest(shipped):
    # The scenario's JSON (the sweeps' run key, the run files, the report) names the map
    # and a digest of its table, not the table nor an object's address.
    import json

    from pmsg_nmpc.io.result_files import plain_json

    sc = load_scenario("faults/saturated_flux_map")
    text = json.dumps(plain_json(sc))
    assert "bmw_i3_fit.csv" in text and "sha256" in text and " at 0x" not in text
    scaled = shipped.psi_d * 1.001
    changed = FluxMap(shipped.i_d, shipped.i_q, scaled, shipped.psi_q, shipped.source)
    assert repr(changed) != repr(shipped) and repr(shipped) == repr(read_flux_map(SHIPPED))
