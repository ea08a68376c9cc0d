"""Scenario → plant and controllers → simulator: the one place that builds a run."""

from __future__ import annotations

from collections.abc import Callable

from pmsg_nmpc.control.current_loop import CurrentController, design_current_loop
from pmsg_nmpc.control.outer import OuterController, make_outer_controller
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.scenario import Scenario
from pmsg_nmpc.sim import Plant, SimResult, simulate


def make_plant(scenario: Scenario) -> Plant:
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


def make_outer_loop(scenario: Scenario, controller: str | None = None) -> OuterController:
    """The outer controller ("nmpc", "pi-id0" or "pi-mtpa"; default: the scenario's)."""
    return make_outer_controller(
        controller or scenario.controller,
        scenario.machine,
        scenario.bus,
        nmpc=scenario.nmpc,
        pi=scenario.pi,
    )


def run_scenario(
    scenario: Scenario,
    controller: str | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Simulate the scenario in closed loop.

    On the switching model every switching interval is recorded (``SimResult.switching``).
    """
    return simulate(
        make_plant(scenario),
        make_current_loop(scenario),
        make_outer_loop(scenario, controller),
        scenario.machine,
        scenario.bus,
        scenario.speed.rpm,
        scenario.load,
        scenario.duration,
        T_s_inner=scenario.current_loop.T_s,
        progress=progress,
        record_switching=scenario.model == "switching",
    )
