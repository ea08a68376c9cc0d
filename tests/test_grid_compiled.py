"""The grid's compiled samples (grid/coupler.py, network.c's grid_chunk) against the
Python loop they replace.

The C does the Python's operations in the same order (compiled with -ffp-contract=off),
so the runs are the same numbers: measured bit for bit. The tests allow 1e-9 of each
column's scale, the bound a faster path may move a result by.
"""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

from pmsg_nmpc.grid.model import Grid, grid_from_scenario, load_grid
from pmsg_nmpc.grid.network import _library
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.plant.loads import (
    ConstantCurrentLoad,
    LoadProfile,
    ResistiveLoad,
)
from pmsg_nmpc.plant.sensors import ChannelParams
from pmsg_nmpc.sim.scenario import load_scenario

REL = 1e-9


@pytest.fixture(autouse=True)
def _compiler():
    if _library() is None:
        if os.environ.get("CI"):
            pytest.fail("the grid's compiled step did not build in CI")
        pytest.skip("no C compiler")


def _same(a: np.ndarray, b: np.ndarray, what: str) -> None:
    assert a.shape == b.shape, what
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    if a.size == 0:
        return
    scale = np.maximum(np.nanmax(np.abs(a), axis=0, initial=0.0), 1.0)
    diff = np.nanmax(np.abs(a - b), axis=0, initial=0.0) / scale
    assert np.all(diff <= REL), (what, diff)


def _compare(grid: Grid, **kw) -> tuple:
    python = simulate_grid(grid, compiled=False, **kw)
    fast = simulate_grid(grid, **kw)
    assert python.compiled_samples == 0
    for k, (a, b) in enumerate(zip(python.units, fast.units, strict=True)):
        _same(a.data, b.data, f"unit {k}")
        assert a.trips == b.trips and len(a.outer_stats) == len(b.outer_stats)
        assert a.regulation_lost_at == b.regulation_lost_at
    for name in ("t", "x", "i_cmd", "p_meas", "delta", "departed", "stored"):
        _same(getattr(python, name), getattr(fast, name), name)
    assert python.left_at == fast.left_at and python.ended_early == fast.ended_early
    return python, fast


def _samples(result) -> int:
    return round((result.grid.duration + result.grid.params.preroll_s) / result.grid.T_s)


def _short(grid: Grid, duration: float) -> Grid:
    return replace(grid, duration=duration, params=replace(grid.params, preroll_s=0.02))


def test_aircraft_its_load_step_and_its_loss_of_g2():
    python, fast = _compare(_short(load_grid("microgrid/aircraft"), 0.16))
    assert python.left_at[1] is not None  # the trip event ran
    # every sample but the outer samples and the event's in C
    assert fast.compiled_samples > 0.9 * _samples(fast)


def test_ship_loss_and_bus_split():
    python, _ = _compare(_short(load_grid("microgrid/ship"), 0.26))
    net = python.network
    tie = [c.name for c in python.grid.cables].index("tie")
    assert python.left_at[3] is not None  # g4's trip
    assert python.x[-1, net.sl["i_c"]][tie] == 0.0  # the bus tie open


def test_coordinated_nmpc_with_records_every_third_sample():
    grid = _short(load_grid("microgrid/aircraft"), 0.07)
    grid = replace(grid, params=replace(grid.params, sharing="coordinated"))
    _, fast = _compare(grid, controller="nmpc", record_every=3)
    assert fast.compiled_samples > 0.9 * _samples(fast)


def test_a_protection_trip_and_the_end_of_a_collapsing_bus():
    """Without the battery the bus collapses after the loss of g2: g1's undervoltage
    protection trips in a sample the C hands back to Python."""
    python, _ = _compare(_short(replace(load_grid("microgrid/aircraft"), batteries=()), 0.2))
    assert python.units[0].trips


def test_underspeed_and_a_battery_at_soc_min():
    grid = _short(load_grid("microgrid/aircraft"), 0.17)
    g2 = grid.generators[1]
    speed = replace(g2.scenario.speed, points=((0.0, 3000.0), (0.15, 3000.0), (0.17, 300.0)))
    g2 = replace(g2, scenario=replace(g2.scenario, speed=speed), trip_below_rpm=2000.0)
    bat = grid.batteries[0]
    small = replace(bat.params, capacity_Ah=0.02, soc0=0.25, soc_min=0.2)
    grid = replace(
        grid, events=(), generators=(grid.generators[0], g2),
        batteries=(replace(bat, params=small),),
    )  # fmt: skip
    python, _ = _compare(grid)
    assert "underspeed" in python.left_at[1][1]


def test_non_ideal_channels():
    """g1's DC-link voltage with gain error, offset, filter, full scale and ADC; its
    speed filtered; its delivered current clipped."""
    grid = _short(load_grid("microgrid/aircraft"), 0.06)
    g1 = grid.generators[0]
    sensors = replace(
        g1.scenario.sensors,
        v_dc=ChannelParams(gain_error=0.01, offset=-0.5, filter_cutoff_hz=5e3,
                           full_scale=800.0, adc_bits=12),
        speed=ChannelParams(filter_cutoff_hz=200.0),
        load_current=ChannelParams(filter_cutoff_hz=300.0, full_scale=150.0),
    )  # fmt: skip
    g1 = replace(g1, scenario=replace(g1.scenario, sensors=sensors))
    _, fast = _compare(replace(grid, generators=(g1, grid.generators[1])))
    assert fast.compiled_samples > 0.9 * _samples(fast)


def test_a_board_it_cannot_step_runs_in_python():
    """A load observer (load_measured = false) is not in the C: the whole run is the
    Python loop, unchanged."""
    grid = _short(load_grid("microgrid/aircraft"), 0.03)
    gens = tuple(
        replace(g, scenario=replace(g.scenario, load_measured=False)) for g in grid.generators
    )
    _, fast = _compare(replace(grid, generators=gens))
    assert fast.compiled_samples == 0


def test_one_generator_grid_takes_the_compiled_path():
    """case 1 as a grid: the compiled samples are today's run too (test_grid.py holds
    it to sim.loop's run)."""
    _, fast = _compare(grid_from_scenario(load_scenario("case1")))
    assert fast.compiled_samples > 0.9 * _samples(fast)


def test_an_outer_controller_that_raises_stops_the_run_as_in_python():
    """An exception in an outer step called back from the C reaches the caller, as it
    does from the Python loop."""
    from pmsg_nmpc.grid.simulate import _boards
    from pmsg_nmpc.sim.loop import PREROLL_REDUCED_S

    grid = _short(load_grid("microgrid/aircraft"), 0.02)
    for compiled in (False, True):
        boards = _boards(grid, None)
        step, calls = boards[1].outer.step, []
        # past the reduced pre-roll's steps: in the grid's samples
        last = round(PREROLL_REDUCED_S / boards[1].T_s_outer) + 30

        def failing(*args, step=step, calls=calls, last=last):
            calls.append(args)
            if len(calls) > last:
                raise ArithmeticError("outer step failed")
            return step(*args)

        boards[1].outer.step = failing  # type: ignore[method-assign]
        with pytest.raises(ArithmeticError, match="outer step failed"):
            simulate_grid(grid, boards=boards, compiled=compiled)
        assert len(calls) == last + 1


def test_board_and_load_variants():
    """g1 without the computational delay, g2's protection off, resistive and
    constant-current loads, no restoration."""
    grid = _short(load_grid("microgrid/aircraft"), 0.07)
    g1, g2 = grid.generators
    loop = replace(g1.scenario.current_loop, delay=0)
    g1 = replace(g1, scenario=replace(g1.scenario, current_loop=loop))
    off = replace(g2.scenario.protection, enabled=False)
    g2 = replace(g2, scenario=replace(g2.scenario, protection=off))
    first, *others = grid.loads
    loads = (
        replace(first, profile=LoadProfile(((0.0, ResistiveLoad(30.0)),))),
        replace(others[0], profile=LoadProfile(((0.0, ConstantCurrentLoad(20.0)),))),
        *others[1:],
    )
    grid = replace(
        grid, generators=(g1, g2), loads=loads,
        params=replace(grid.params, restoration=False),
    )  # fmt: skip
    _, fast = _compare(grid, controller="nmpc")
    assert fast.compiled_samples > 0.9 * _samples(fast)
