"""The DC microgrid: a one-generator grid is today's run; the grid's energy balance."""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

from pmsg_nmpc.grid.metrics import (
    energy_balance,
    grid_checks,
    grid_metrics,
    node_voltages,
    output_power,
)
from pmsg_nmpc.grid.model import grid_from_scenario, load_grid
from pmsg_nmpc.grid.network import Network
from pmsg_nmpc.grid.sharing import droop_equilibrium
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.sim.build import run_scenario
from pmsg_nmpc.sim.scenario import load_scenario

# Energy balance: every flow is a state of the network's RK4, so the balance's residual
# is the integrator's error on the stored energy (a quadratic of the state), ≈ 1e-10 of
# the energy exchanged on the cases; the target is 1e-8.
ENERGY_REL = 1e-8


@pytest.mark.parametrize("name", ["case1", "case2"])
def test_one_generator_grid_is_todays_run(name):
    """The coupler reduces to sim.loop's arithmetic for one unit: every recorded column
    of every sample within 1e-12 (relative to the column's scale; bit for bit today)."""
    sc = load_scenario(name)
    ref = run_scenario(sc)
    res = simulate_grid(grid_from_scenario(sc))
    unit = res.units[0]
    assert unit.data.shape == ref.data.shape
    scale = np.maximum(np.nanmax(np.abs(ref.data), axis=0), 1.0)
    diff = np.nanmax(np.abs(unit.data - ref.data), axis=0) / scale
    assert np.all(diff <= 1e-12), diff
    assert np.array_equal(np.isnan(unit.data), np.isnan(ref.data))
    assert len(unit.outer_stats) == len(ref.outer_stats)
    balance = energy_balance(res)
    assert abs(balance["relative"]) < ENERGY_REL, balance
    assert balance["loads_J"] > 0.9 * balance["mechanical_J"]


def random_sample(net: Network, u, rng: np.random.Generator) -> np.ndarray:
    """A random state of ``net`` around 540 V, with random inputs written into ``u``
    (duties, speeds, loads of every kind, battery commands, units and nodes on or off)."""
    x = net.initial_state() + rng.normal(size=net.size) * 10.0
    x[net.sl["v"]] += 540.0
    x[net.sl["v_dmp"]] += 540.0
    x[net.sl["soc"]] = rng.random(net.B)
    u.d_d[:], u.d_q[:] = rng.normal(size=net.G) * 0.3, rng.normal(size=net.G) * 0.3
    u.omega[:] = rng.random(net.G) * 3000.0
    u.load_kind[:] = rng.integers(0, 3, net.Lj)
    u.load_value[:] = rng.random(net.Lj) * 3e4 + 1.0
    u.load_knee[:] = 200.0
    u.i_cmd[:] = rng.normal(size=net.B) * 50.0
    u.gen_on[:], u.cable_on[:] = rng.integers(0, 2, net.G), rng.integers(0, 2, net.Cc)
    u.node_on[:] = rng.integers(0, 2, net.N)
    return x


def test_compiled_network_step_is_the_python_one():
    """network.c does network.py's operations in the same order: bit for bit."""
    net = Network(load_grid("microgrid/aircraft"))
    if net._lib is None:
        if os.environ.get("CI"):
            pytest.fail("the grid's compiled step did not build in CI")
        pytest.skip("no C compiler")
    u = net.inputs()
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = random_sample(net, u, rng)
        assert np.array_equal(net.advance(x, u, 25e-6), net.advance_python(x, u, 25e-6))


@pytest.fixture(scope="module")
def aircraft():
    grid = load_grid("microgrid/aircraft")
    result = simulate_grid(grid)
    return grid, result, grid_metrics(result)


def test_aircraft_energy_balance(aircraft):
    _, result, metrics = aircraft
    balance = metrics["energy_balance"]
    assert abs(balance["relative"]) < ENERGY_REL, balance
    assert balance["battery_chemical_J"] > 0 and balance["departed_J"] > 0


def test_droop_sharing_reaches_the_droop_laws_steady_state():
    """Without restoration, after the shared load step, each generator's power is the
    one the droop law's DC power flow (solved apart, grid/sharing.py) gives, within
    0.5 % (the target); measured: ≈ 0.01 % after 0.25 s."""
    grid = load_grid("microgrid/aircraft")
    grid = replace(grid, events=(), duration=0.3, params=replace(grid.params, restoration=False))
    result = simulate_grid(grid)
    t, p = result.t, output_power(result)
    steady = t >= t[-1] - 5e-3
    loads = [ld.profile.at(t[-1]) for ld in grid.loads]
    expected = droop_equilibrium(grid, loads, [True, True])["power"]
    simulated = p[steady].mean(axis=0)
    assert np.all(np.abs(simulated / expected - 1.0) < 5e-3), (simulated, expected)
    # the cables' drops make the shares differ from the ratings' (50/50)
    assert abs(simulated[0] / simulated.sum() - 0.5) > 5e-3
    # without restoration the bus sits below v_ref by the droop
    v_main = node_voltages(result)[steady, grid.node_names.index("main")].mean()
    assert v_main < grid.params.v_ref - 0.01 * grid.params.v_ref


def test_restoration_brings_the_bus_back_within_50_ms(aircraft):
    grid, _, metrics = aircraft
    step = metrics["nodes"]["main"]["levels"][1]  # the shared load step at 0.05 s
    assert step["start_s"] == pytest.approx(0.05)
    assert step["settling_ms"] is not None and step["settling_ms"] <= 50.0
    assert abs(step["v_steady_V"] - grid.params.v_ref) <= 0.01 * grid.params.v_ref


def test_loss_of_a_generator_with_the_battery(aircraft):
    """g2 trips at 80 % of the pair's rating: g1 and the battery hold every node within
    [v_min, v_max], no other unit trips, and the verdict says so."""
    grid, result, metrics = aircraft
    assert result.left_at[1] is not None and result.left_at[1][0] == pytest.approx(0.15)
    assert result.left_at[0] is None and not result.ended_early
    checks = grid_checks(result, metrics)
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    names = {c.name for c in checks}
    assert {"node main bounds", "node g1 bounds", "unit g1 trips"} <= names
    after = metrics["units"]["battery"]["levels"][2]["power_kW"]
    assert after > 20.0  # the battery carries what g1 cannot
    demand = metrics["capability"][1]["demand_kW"]
    assert demand == pytest.approx(0.8 * 120.0)


def test_loss_without_the_battery_names_the_load_beyond_reach():
    grid = load_grid("microgrid/aircraft")
    result = simulate_grid(replace(grid, batteries=()))
    checks = grid_checks(result, grid_metrics(result))
    failed = {c.name: c for c in checks if not c.passed}
    assert "capability" in failed and "load actuators exceeds" in failed["capability"].detail
    assert "node main bounds" in failed


def test_ship_bus_tie_fault_splits_the_bus():
    """The ship: g4 lost, then the bus tie opens: each section carries its own loads
    (g3 alone the starboard propulsion), every node in bounds, the energy balance closes."""
    grid = load_grid("microgrid/ship")
    result = simulate_grid(grid)
    metrics = grid_metrics(result)
    assert abs(metrics["energy_balance"]["relative"]) < ENERGY_REL
    checks = grid_checks(result, metrics)
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    net, t = result.network, result.t
    tie = [c.name for c in grid.cables].index("tie")
    i_tie = result.x[:, net.sl["i_c"]][:, tie]
    before = (t > 0.245) & (t < 0.25)
    assert np.mean(np.abs(i_tie[before])) > 20.0  # the tie carried port's excess
    assert np.all(i_tie[t > 0.25] == 0.0)
    g3 = metrics["units"]["g3"]["levels"][-1]["power_kW"]
    stbd = metrics["capability"][-1]["loads_kW"]["propulsion_stbd"]
    assert stbd < g3 < stbd + 1.0  # its load and the starboard bleeder and cable losses


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["cable"][0].update({"to": "nowhere"}), "unknown node"),
        (lambda d: d["unit"][0].update({"colour": 1}), "colour"),
        (lambda d: d["event"][0].update({"unit": "g9"}), "unknown trip target"),
        (lambda d: d["grid"].update({"sharing": "vote"}), "sharing"),
        (lambda d: d["unit"][0].update({"load": []}), "belongs to the grid"),
        (
            lambda d: (d["unit"][0].update({"model": "switching"}), d["unit"][2].update(node="g1")),
            "battery on the DC link of a switching generator",
        ),
        (lambda d: d.update({"requirements": {"ripple_pp_V": 2.0}}), "not checked on a grid"),
    ],
)
def test_grid_file_errors_say_what_is_wrong(edit, message):
    from pmsg_nmpc.errors import ParameterError
    from pmsg_nmpc.grid.model import grid_from_table
    from pmsg_nmpc.params import read_toml
    from pmsg_nmpc.sim.scenario import resources

    path = resources.files("pmsg_nmpc.sim.scenarios") / "microgrid" / "aircraft.toml"
    with resources.as_file(path) as p:
        data = read_toml(p)
    edit(data)
    with pytest.raises(ParameterError, match=message):
        grid_from_table(data, "aircraft.toml")


def test_battery_reaching_its_limits():
    """After the loss of g2: a battery with a 40 A limit sits at it, one nearly empty
    stops at soc_min; neither can hold the bus, and the verdict names the load."""
    grid = load_grid("microgrid/aircraft")
    bat = grid.batteries[0]
    limited = replace(
        grid, batteries=(replace(bat, params=replace(bat.params, i_discharge_max_A=40.0)),)
    )
    result = simulate_grid(limited)
    metrics = grid_metrics(result)
    assert metrics["units"]["battery"]["at_current_limit_s"] > 0.05
    assert metrics["units"]["battery"]["i_out_max_A"] <= 40.0 + 1e-9
    failed = {c.name: c for c in grid_checks(result, metrics) if not c.passed}
    assert "load actuators exceeds" in failed["capability"].detail

    small = replace(bat.params, capacity_Ah=0.02, soc0=0.25, soc_min=0.2)
    empty = replace(grid, batteries=(replace(bat, params=small),))
    result = simulate_grid(empty)
    soc = result.x[:, result.network.sl["soc"]][:, 0]
    i_cmd = result.i_cmd[:, 0]
    reached = np.flatnonzero(soc <= 0.2)
    assert reached.size and np.all(i_cmd[reached] <= 0.0)  # no discharge at soc_min
    assert soc.min() > 0.2 - 0.002  # it stops there (within one step's discharge)
    metrics = grid_metrics(result)
    assert metrics["capability"][-1]["exceeded_by"] == "actuators"


def test_loss_by_a_collapsing_speed_trips_on_underspeed():
    """g2's engine runs down from 3000 rpm at 0.15 s: its underspeed trip (2000 rpm)
    opens its breaker; g1 and the battery hold the bus, the verdict passes."""
    grid = load_grid("microgrid/aircraft")
    g2 = grid.generators[1]
    speed = replace(g2.scenario.speed, points=((0.0, 3000.0), (0.15, 3000.0), (0.17, 300.0)))
    g2 = replace(g2, scenario=replace(g2.scenario, speed=speed), trip_below_rpm=2000.0)
    result = simulate_grid(replace(grid, events=(), generators=(grid.generators[0], g2)))
    left = result.left_at[1]
    assert left is not None and "underspeed" in left[1]
    # the outer period's speed sample after the speed falls below 2000 rpm (≈ 0.1574 s)
    assert 0.1574 <= left[0] <= 0.1574 + 0.5e-3
    metrics = grid_metrics(result)
    checks = grid_checks(result, metrics)
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    assert abs(metrics["energy_balance"]["relative"]) < ENERGY_REL


def test_sweep_over_unit_parameters_on_dask():
    """Two droop gains on a local Dask cluster: each point's row; a larger droop gain on
    g1 moves load to g2 (the droop law), and an unknown axis is refused before any run."""
    from pmsg_nmpc.errors import ParameterError
    from pmsg_nmpc.grid.sweep import points, sweep_grid

    grid = load_grid("microgrid/aircraft")
    grid = replace(grid, events=(), duration=0.06, params=replace(grid.params, restoration=False))
    with pytest.raises(ParameterError, match="no unit"):
        points(grid, {"g9.droop_V_per_kW": [1.0]})
    rows = sweep_grid(grid, {"g1.droop_V_per_kW": [0.25, 0.5]}, workers=2)
    assert [r["g1.droop_V_per_kW"] for r in rows] == [0.25, 0.5]
    assert all(abs(r["energy_balance"]) < ENERGY_REL for r in rows)
    assert rows[1]["g1_power_end_kW"] < rows[0]["g1_power_end_kW"]
    assert rows[1]["g2_power_end_kW"] > rows[0]["g2_power_end_kW"]


def test_a_battery_on_a_lost_generators_node_stops_with_it():
    """The battery on g2's DC link: when g2 trips, its node leaves the grid and the
    battery with it; the balance still closes."""
    grid = load_grid("microgrid/aircraft")
    bat = replace(grid.batteries[0], node="g2")
    result = simulate_grid(replace(grid, batteries=(bat,), duration=0.16))
    after = result.t > 0.15
    assert np.all(result.x[after, result.network.sl["i_o"]] == 0.0)
    assert abs(energy_balance(result)["relative"]) < ENERGY_REL


def test_a_units_flux_map_is_read_from_the_grid_files_folder(tmp_path, monkeypatch):
    """A unit's relative ``flux_map`` names a file beside the grid file, whatever the
    working directory."""
    from pmsg_nmpc.sim.scenario import resources

    scenarios = resources.files("pmsg_nmpc.sim.scenarios")
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "g1.csv").write_text((scenarios / "maps" / "bmw_i3_fit.csv").read_text())
    text = (scenarios / "microgrid" / "aircraft.toml").read_text()
    first_machine = "[unit.machine]  # BMW i3, Table I"
    assert first_machine in text
    text = text.replace(
        first_machine, f'[unit.plant.saturation]\nflux_map = "maps/g1.csv"\n{first_machine}', 1
    )
    (tmp_path / "grid.toml").write_text(text)
    monkeypatch.chdir(tmp_path / "maps")
    grid = load_grid(tmp_path / "grid.toml")
    magnetics = [g.scenario.plant_saturation for g in grid.generators]
    assert type(magnetics[0]).__name__ == "FluxMap" and magnetics[1] is None
