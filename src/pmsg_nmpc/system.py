"""Scenario → plant and controllers → simulator: the one place that builds a run."""

from __future__ import annotations

from collections.abc import Callable

from pmsg_nmpc.control.current_loop import CurrentController, design_current_loop
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.scenario import Scenario
from pmsg_nmpc.sim import SimResult, simulate


def make_plant(scenario: Scenario):
    """The plant model the scenario names ("averaged" or "switching")."""
    if scenario.model == "switching":
        from pmsg_nmpc.plant.switching import SwitchingPlant

        return SwitchingPlant(
            scenario.machine,
            scenario.bus,
            f_sw=1.0 / scenario.current_loop.T_s,
            dead_time=scenario.dead_time,
        )
    return AveragedPlant(scenario.machine, scenario.bus)


def make_current_loop(scenario: Scenario) -> CurrentController:
    """The inner dq current loop, designed for the scenario's machine."""
    return CurrentController(
        design_current_loop(scenario.machine, scenario.current_loop), scenario.machine
    )


def make_outer_loop(scenario: Scenario, controller: str | None = None):
    """The outer controller ("nmpc", "pi-id0" or "pi-mtpa"; default: the scenario's)."""
    name = controller or scenario.controller
    if name == "nmpc":
        from pmsg_nmpc.control.nmpc import Nmpc

        return Nmpc(scenario.machine, scenario.bus, scenario.nmpc)
    from pmsg_nmpc.control.baselines import make_baseline

    return make_baseline(name, scenario.machine, scenario.bus, scenario.pi, scenario.nmpc.T_s)


def run_scenario(
    scenario: Scenario,
    controller: str | None = None,
    progress: Callable[[float], None] | None = None,
    plant=None,
) -> SimResult:
    """Simulate the scenario in closed loop (``plant`` overrides the scenario's model)."""
    return simulate(
        plant if plant is not None else make_plant(scenario),
        make_current_loop(scenario),
        make_outer_loop(scenario, controller),
        scenario.machine,
        scenario.bus,
        scenario.speed.rpm,
        scenario.load,
        scenario.duration,
        T_s_inner=scenario.current_loop.T_s,
        progress=progress,
    )
