"""Generators with the switching model in a grid (grid/switching.py): a one-generator
grid is today's switching run, the energy balance closes, the droop share is the
averaged model's."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_grid import random_sample

import pmsg_nmpc.grid.switching as grid_switching
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.grid.metrics import energy_balance, node_voltages, output_power
from pmsg_nmpc.grid.model import Grid, grid_from_scenario, load_grid
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.plant.switching import SwitchingPlant
from pmsg_nmpc.sim.build import run_scenario
from pmsg_nmpc.sim.scenario import load_scenario

# A switching unit's flows are integrated with its plant's own RK4 steps (≤ T/4), so the
# balance's residual is that integrator's error on the stored energy, larger than the
# averaged plant's (its ripple's steep currents): 6e-9 and 9e-9 measured on case 1 and
# case 2, falling as the plant's step is halved (test below). Hence 3e-8, not 1e-8.
SWITCHING_ENERGY_REL = 3e-8


# faults/dead_time_4us_ramp_down (cut to 20 ms: its ramp starts at 10 ms) compensates its
# dead time, so its board samples t_d/2 after the carrier peak, and so must the grid:
# sampled at the peak instead, the currents were 29 % of their scale apart (measured).
@pytest.mark.parametrize(
    "name, duration", [("case1", None), ("case2", None), ("faults/dead_time_4us_ramp_down", 0.02)]
)
def test_one_generator_switching_grid_is_todays_switching_run(name, duration):
    """The coupler with a switching unit and no cable runs sim.loop's operations on
    the same plant, sampled where its board samples: every recorded column within
    1e-12 of its scale (0 today)."""
    sc = load_scenario(name).with_options(model="switching", duration=duration)
    ref = run_scenario(sc)
    res = simulate_grid(grid_from_scenario(sc))
    unit = res.units[0]
    assert unit.data.shape == ref.data.shape
    scale = np.maximum(np.nanmax(np.abs(ref.data), axis=0), 1.0)
    diff = np.nanmax(np.abs(unit.data - ref.data), axis=0) / scale
    assert np.all(diff <= 1e-12), diff
    assert len(unit.outer_stats) == len(ref.outer_stats)
    balance = energy_balance(res)
    assert abs(balance["relative"]) < SWITCHING_ENERGY_REL, balance
    assert balance["loads_J"] > 0.9 * balance["mechanical_J"]


def test_switching_residual_is_the_plants_integrator(monkeypatch):
    """Halving the switching plant's largest RK4 step shrinks the residual by more than
    4 (RK4: 2⁴ = 16 in the limit; measured 12): an integrator's error, not a missing
    flow, which would not move with the step."""
    sc = load_scenario("case1").with_options(model="switching", duration=0.03)
    grid = grid_from_scenario(sc)
    coarse = energy_balance(simulate_grid(grid))["relative"]
    make = grid_switching.make_plant

    def finer(scenario):
        p = make(scenario)
        return SwitchingPlant(p.machine, p.bus, p.f_sw, p.dead_time, max_step=p.period / 8)

    monkeypatch.setattr(grid_switching, "make_plant", finer)
    fine = energy_balance(simulate_grid(grid))["relative"]
    assert abs(fine) * 4 < abs(coarse), (coarse, fine)


def _aircraft(g1_model: str) -> Grid:
    """The shipped aircraft bus over its load step (80 ms after a 20 ms pre-roll), g1
    with ``g1_model``."""
    grid = load_grid("microgrid/aircraft")
    grid = replace(grid, duration=0.08, params=replace(grid.params, preroll_s=0.02))
    g1 = grid.generators[0]
    g1 = replace(g1, scenario=g1.scenario.with_options(model=g1_model))
    return replace(grid, generators=(g1, *grid.generators[1:]))


def test_aircraft_with_a_switching_generator():
    """g1 switching on its feeder, g2 averaged: the energy balance closes (the coupling's
    hold reported apart), the bus stays in its bounds and g1 delivers what the averaged
    g1 delivers (the averaged bridge is the switching bridge's average over a period:
    0.02 % apart measured; 0.5 % allowed for the ripple's second-order effects)."""
    res = simulate_grid(_aircraft("switching"))
    ref = simulate_grid(_aircraft("averaged"))
    assert not res.ended_early and res.left_at == (None, None)
    assert res.compiled_samples == 0  # a switching grid runs in the Python loop
    balance = energy_balance(res)
    # every flow integrated (network: its RK4; g1: its plant's steps): 2e-10 measured
    assert abs(balance["relative"]) < 1e-8, balance
    # the hold at g1's node (its cable current held for the plant, its voltage at t + T
    # for the network): per interval I_h(t) ∫v dt - v(t+T) ∫i dt ≈ ½T (p(t) - p(t+T)),
    # p = v i_c the power into the feeder, which telescopes: the run's coupling is ½T
    # (p(0) - p(end)), a boundary term, not an accumulating error (the rest are the
    # trapezoid's second-order terms: 7-17 % of it measured over 60-100 ms)
    net, x = res.network, res.x
    p = x[:, 0] * x[:, net.sl["i_c"].start]  # g1's node, feeder1 (from g1)
    boundary = 0.5 * 25e-6 * (p[0] - p[-1])
    assert abs(balance["coupling_J"] - boundary) < 0.3 * abs(boundary), (balance, boundary)
    assert 0 < abs(balance["coupling_relative"]) < 1e-4, balance
    v = node_voltages(res)
    assert np.nanmin(v) > 420.0 and np.nanmax(v) < 670.0
    for a, b in ((0.045, 0.05), (0.075, 0.08)):  # before and after the load step
        w = (res.t >= a) & (res.t < b)
        p, p_ref = np.mean(output_power(res)[w], axis=0), np.mean(output_power(ref)[w], axis=0)
        assert np.all(np.abs(p - p_ref) < 5e-3 * p_ref), (p, p_ref)


def test_a_battery_on_a_switching_dc_link_is_refused():
    grid = load_grid("microgrid/aircraft").with_model("switching")
    battery = replace(grid.batteries[0], node="g1")
    with pytest.raises(ParameterError, match="switching generator"):
        replace(grid, batteries=(battery,))


def test_compiled_network_step_with_a_switching_unit_is_the_python_one():
    """network.c's grid_advance_ext does Network.derivative's operations with g1 held
    out (its plant's): bit for bit, e_ext_in included."""
    from pmsg_nmpc.grid.network import Network

    net = Network(_aircraft("switching"))
    assert net._lib is not None, "the grid's compiled step did not build"
    u = net.inputs()
    rng = np.random.default_rng(2)
    moved = 0.0
    for _ in range(50):
        x = random_sample(net, u, rng)
        y = net.advance(x, u, 25e-6)
        assert np.array_equal(y, net.advance_python(x, u, 25e-6))
        g1 = [net.sl[k].start for k in ("v", "i_d", "i_q", "e_mech")]
        assert np.array_equal(y[g1], x[g1])  # g1 is its plant's
        moved += abs(y[net.sl["e_ext_in"].start] - x[net.sl["e_ext_in"].start])
    assert moved > 0


def test_a_grid_sweep_takes_the_switching_model(tmp_path):
    """``sweep --model switching``: every point's generators switching, keyed apart from
    the averaged points (a resumed sweep does not mix them)."""
    from pmsg_nmpc.grid.sweep import expand_grid
    from pmsg_nmpc.sweep.spec import load_sweep

    spec_file = tmp_path / "droop.toml"
    spec_file.write_text(
        'name = "droop"\nbase = "microgrid/aircraft"\n[grid]\n"g1.droop_V_per_kW" = [0.25, 0.5]\n'
    )
    spec = load_sweep(spec_file)
    switching, averaged = expand_grid(spec, model="switching"), expand_grid(spec)
    assert len(switching) == 2
    for point in switching:
        assert {g.scenario.model for g in point.scenario.generators} == {"switching"}
    assert not {p.key for p in switching} & {p.key for p in averaged}


def test_a_load_on_a_switching_dc_link_beside_its_cable():
    """The plant then carries the load and the held cable current (its Python
    reference): the constant-power loads' energy is exact (P t summed over the levels,
    whichever node each is on), the balance closes as with the load on the main bus."""
    grid = _aircraft("switching")
    loads = list(grid.loads)
    loads[0] = replace(loads[0], node="g1")  # the avionics on g1's DC link
    grid = replace(grid, loads=tuple(loads), duration=0.06)
    res = simulate_grid(grid)
    assert not res.ended_early
    balance = energy_balance(res)
    end = float(res.t[-1])  # the last recorded sample: 66 kW to 0.05 s, then 96 kW
    assert balance["loads_J"] == pytest.approx(66e3 * 0.05 + 96e3 * (end - 0.05), rel=1e-12)
    assert abs(balance["relative"]) < 1e-8, balance
    assert 0 < abs(balance["coupling_relative"]) < 1e-4, balance


def _compensated_aircraft(comp_s: float = 4e-6) -> Grid:
    """The aircraft bus with g1 switching, a 4 µs dead time, compensated by ``comp_s``."""
    grid = _aircraft("switching")
    g1 = grid.generators[0]
    loop = replace(g1.scenario.current_loop, dead_time_comp_s=comp_s)
    g1 = replace(g1, scenario=replace(g1.scenario, dead_time=4e-6, current_loop=loop))
    return replace(grid, generators=(g1, *grid.generators[1:]))


def test_aircraft_with_a_compensated_switching_generator():
    """g1 sampled inside the period on its feeder: the energy balance closes as with g1
    sampled at the peak (2e-10 measured, 1e-8 allowed: the integrators' errors), the
    bus holds, and the coupling's hold is the uncompensated run's (the grid's state stays
    at the periods' starts, so the hold is the same one): 0.4 % apart measured, 5 %
    allowed for the duties that differ with the sample instant. (With the 4 µs dead
    time that hold is ≈ 5 times the boundary term ½T (p(0) - p(end)), compensated or
    not, measured: the dead time's ripple, not the sampling.)"""
    res = simulate_grid(_compensated_aircraft())
    ref = simulate_grid(_compensated_aircraft(comp_s=0.0))
    assert not res.ended_early and res.left_at == (None, None)
    balance, balance_ref = energy_balance(res), energy_balance(ref)
    assert abs(balance["relative"]) < 1e-8, balance
    coupling, coupling_ref = balance["coupling_J"], balance_ref["coupling_J"]
    assert abs(coupling - coupling_ref) < 0.05 * abs(coupling_ref), (coupling, coupling_ref)
    v = node_voltages(res)
    assert np.nanmin(v) > 420.0 and np.nanmax(v) < 670.0


class _TripsAt:
    """A board whose gates go off from its ``n``-th step on (its protection's trip)."""

    def __init__(self, board, n: int) -> None:
        self._board, self._n = board, n

    def __getattr__(self, name):
        return getattr(self._board, name)

    def step(self, m):
        out = self._board.step(m)
        self._n -= 1
        return out._replace(gates_on=False) if self._n < 0 else out


@pytest.mark.parametrize("compensated", [False, True])
def test_a_switching_unit_tripped_by_its_protection_leaves_the_grid(compensated):
    """g1's gates off at t = 30 ms: sampled at the peak it leaves at that sample; sampled
    inside the period its period after that sample was integrated with the gates on (as
    sim.loop does), so it leaves at the next sample. The balance closes either way
    (the energy it held departs with it)."""
    from pmsg_nmpc.grid.simulate import _boards

    grid = _compensated_aircraft() if compensated else _aircraft("switching")
    T_s, n_pre = grid.T_s, round(grid.params.preroll_s / grid.T_s)
    boards = _boards(grid, None)
    boards[0] = _TripsAt(boards[0], n_pre + 1200)
    res = simulate_grid(grid, boards=boards)
    left = res.left_at[0]
    assert left is not None and "protection tripped" in left[1]
    assert left[0] == pytest.approx((1200 + compensated) * T_s, abs=1e-12)
    assert res.left_at[1] is None
    balance = energy_balance(res)
    assert balance["departed_J"] > 0
    assert abs(balance["relative"]) < 1e-8, balance


def test_a_grid_file_takes_a_compensated_switching_unit():
    """``[unit.current_loop] dead_time_comp_s`` on a switching unit (refused while the
    grid sampled its units at the carrier peak only): the unit's board samples t_d/2
    after the peak and so does its plant in the run."""
    from pmsg_nmpc.grid.model import grid_from_table
    from pmsg_nmpc.grid.simulate import _boards
    from pmsg_nmpc.params import read_toml
    from pmsg_nmpc.sim.scenario import resources

    path = resources.files("pmsg_nmpc.sim.scenarios") / "microgrid" / "aircraft.toml"
    with resources.as_file(path) as p:
        data = read_toml(p)
    data["unit"][0].update(
        {"model": "switching", "dead_time_s": 3e-6, "current_loop": {"dead_time_comp_s": 3e-6}}
    )
    grid = grid_from_table(data, "aircraft.toml")
    assert grid.generators[0].scenario.current_loop.dead_time_comp_s == 3e-6
    boards = _boards(grid, None)
    assert boards[0].sample_delay == 1.5e-6 and boards[1].sample_delay == 0.0
    seen = []
    make = grid_switching.SwitchingUnits.sample_inside

    def spy(self, g, t_s, d_start):
        make(self, g, t_s, d_start)
        seen.append((g, self.plants[g].sample_delay))

    grid = replace(grid, duration=0.002, params=replace(grid.params, preroll_s=0.002))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(grid_switching.SwitchingUnits, "sample_inside", spy)
        assert not simulate_grid(grid).ended_early
    assert seen == [(0, 1.5e-6)]
