"""Scenario → plant and controllers → simulator: the one place that builds a run."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from pmsg_nmpc.control.board import Board, DriveController, StartState
from pmsg_nmpc.control.current_loop import CurrentController, CurrentLoopDesign, CurrentLoopParams
from pmsg_nmpc.control.current_loop import design_current_loop as _design_current_loop
from pmsg_nmpc.control.flux_estimator import Adaptation
from pmsg_nmpc.control.load_observer import LoadFeedforward, LoadObserver
from pmsg_nmpc.control.optimal import max_deliverable_power as _max_deliverable_power
from pmsg_nmpc.control.outer import REGISTRY, OuterController, make_outer_controller
from pmsg_nmpc.control.protection import Protection
from pmsg_nmpc.control.voltage_scale import VoltageScale
from pmsg_nmpc.errors import InfeasibleOperatingPoint
from pmsg_nmpc.native.disk_cache import cached
from pmsg_nmpc.params import MachineParams
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.plant.sensors import Sensors
from pmsg_nmpc.sim.loop import Plant, Profile, Recording, simulate
from pmsg_nmpc.sim.metrics import switching_windows
from pmsg_nmpc.sim.result import SimResult
from pmsg_nmpc.sim.scenario import Scenario, apply_changes

if TYPE_CHECKING:
    from pmsg_nmpc.control.baselines import PiBaseline
    from pmsg_nmpc.control.nmpc.controller import Nmpc

# Per-process memos of the per-problem work that does not depend on the run: the inputs
# are frozen (hashable) dataclasses and the results are only read. A sweep's worker runs
# many scenarios with the same machine, tuning or speed: the SDP design (≈ 60 ms) and the
# capability search (≈ 60 ms) are done once per distinct input instead of once per run
# (and both are kept on disk between processes).


@functools.lru_cache(maxsize=64)
def design_current_loop(machine: MachineParams, params: CurrentLoopParams) -> CurrentLoopDesign:
    """``control.current_loop.design_current_loop``, memoised per process."""
    return _design_current_loop(machine, params)


@functools.lru_cache(maxsize=1024)
def max_deliverable_power(
    machine: MachineParams, speed_rpm: float, v_dc: float, include_rs: bool = False
) -> float:
    """``control.optimal.max_deliverable_power``, memoised per process and on disk
    (``native.disk_cache``: a warm run's start-up check does not import scipy.optimize)."""
    from pmsg_nmpc.control import optimal

    return cached(
        "max_power",
        (machine, float(speed_rpm), float(v_dc), bool(include_rs)),
        lambda: _max_deliverable_power(machine, speed_rpm, v_dc, include_rs),
        sources=[Path(optimal.__file__)],
        libraries=("numpy", "scipy"),
    )


def make_plant(scenario: Scenario) -> Plant:
    """The plant model the scenario names ("averaged" or "switching"), built from what the
    plant is (``plant_machine``, ``plant_bus``)."""
    magnetics = scenario.plant_magnetics  # [plant.saturation] at the magnets' temperature
    if scenario.model == "switching" and magnetics is not None:
        from pmsg_nmpc.plant.saturation import SaturatedSwitchingPlant

        return SaturatedSwitchingPlant(
            scenario.plant_machine,
            scenario.plant_bus,
            magnetics,
            f_sw=1.0 / scenario.current_loop.T_s,
            dead_time=scenario.dead_time,
            device_drop=scenario.device_drop,
            device_resistance=scenario.device_resistance,
        )
    if scenario.model == "switching":
        from pmsg_nmpc.plant.switching import SwitchingPlant

        return SwitchingPlant(
            scenario.plant_machine,
            scenario.plant_bus,
            f_sw=1.0 / scenario.current_loop.T_s,
            dead_time=scenario.dead_time,
            device_drop=scenario.device_drop,
            device_resistance=scenario.device_resistance,
        )
    if magnetics is not None:
        from pmsg_nmpc.plant.saturation import SaturatedAveragedPlant

        return SaturatedAveragedPlant(scenario.plant_machine, scenario.plant_bus, magnetics)
    plant = AveragedPlant(scenario.plant_machine, scenario.plant_bus)
    temperature = scenario.plant_temperature
    if temperature is not None and temperature.is_profile:  # a warm-up over the run
        from pmsg_nmpc.control.board import outer_ratio
        from pmsg_nmpc.plant.temperature import TemperatureProfilePlant
        from pmsg_nmpc.sim.loop import PREROLL_FULL_S

        T_s = scenario.current_loop.T_s
        ratio = outer_ratio(scenario.nmpc.T_s, T_s)
        # The plant's clock is the run's: from a steady start the simulator's full-loop
        # pre-roll (n_pre samples, ``sim.loop.simulate``) runs before t = 0.
        n_pre = round(PREROLL_FULL_S / T_s / ratio) * ratio if scenario.start_v_dc is None else 0
        machine_20 = apply_changes(
            scenario.machine, scenario.plant_machine_changes, "[plant.machine]"
        )
        return TemperatureProfilePlant(plant, machine_20, temperature, -n_pre * T_s)
    return plant


def make_current_loop(scenario: Scenario) -> CurrentController:
    """The inner dq current loop, designed for the scenario's machine."""
    return CurrentController(
        design_current_loop(scenario.machine, scenario.current_loop), scenario.machine
    )


def current_loop_lag(scenario: Scenario) -> float:
    """Lag of the scenario's current loop (s), the NMPC's ``current_lag``: the area
    between a unit step of the q-current reference and the current's response,
    Σ_k (1 - y_k) T_s over 200 samples, on the averaged plant at standstill and v_ref,
    a step of a tenth of I_peak from zero. It is the designed loop's, wherever the
    voltage leaves it headroom (measured: 66.6 µs for the shipped design at 0, 7000 and
    8000 rpm from the cases' first loads); steps the voltage limit slows take longer.
    The dead-time compensation is left out: the averaged plant has no dead time."""
    loop = replace(scenario.current_loop, dead_time_comp_s=0.0)
    return _current_loop_lag(scenario.machine, loop, scenario.bus.v_ref)


@functools.lru_cache(maxsize=64)
def _current_loop_lag(machine: MachineParams, params: CurrentLoopParams, v_dc: float) -> float:
    from pmsg_nmpc.sim.step_response import reference_step_test

    start, end = (0.0, 0.0), (0.0, -0.1 * machine.i_peak)
    controller = CurrentController(design_current_loop(machine, params), machine)
    response = reference_step_test(controller, 0.0, start, end, v_dc=v_dc)
    return float(np.sum(1.0 - response.i_q / end[1]) * params.T_s)


def make_outer_loop(
    scenario: Scenario, controller: str | None = None, voltage_scale: VoltageScale | None = None
) -> OuterController:
    """The outer controller (one of ``OUTER_CONTROLLERS``; default: the scenario's);
    ``voltage_scale`` is the NMPC's estimate of κ when it learns the voltage.
    ``nmpc-tuned`` gets the lag of the scenario's current loop (``current_loop_lag``)."""
    name = controller or scenario.controller
    nmpc = scenario.nmpc
    if name in REGISTRY and REGISTRY[name].needs_current_lag:
        nmpc = replace(nmpc, current_lag=current_loop_lag(scenario))
    return make_outer_controller(
        name,
        scenario.machine,
        scenario.bus,
        nmpc=nmpc,
        pi=scenario.pi,
        voltage_scale=voltage_scale,
    )


def check_initial_operating_point(scenario: Scenario) -> None:
    """InfeasibleOperatingPoint if the machine cannot deliver the first load at v_ref.

    The run starts in the steady state of its first load; one the machine cannot carry
    has none, so it is refused before the run, with the largest deliverable power.
    """
    bus = scenario.plant_bus
    first = scenario.load.at(0.0)
    power = bus.v_ref * first.current(bus.v_ref) + bus.v_ref**2 / bus.R
    speed = scenario.speed.rpm(0.0)
    p_max = max_deliverable_power(scenario.plant_machine, speed, bus.v_ref, include_rs=True)
    if power > p_max:
        raise InfeasibleOperatingPoint(speed, power, bus.v_ref, p_max)


def make_board(scenario: Scenario, controller: str | None = None) -> DriveController:
    """The Python board of the scenario, designed from its ``machine`` and ``bus`` (what
    its designer believes); ``controller`` overrides the scenario's outer controller."""
    machine, bus, T_s = scenario.machine, scenario.bus, scenario.current_loop.T_s
    observer = feedforward = None
    if not scenario.load_measured:
        observer = LoadObserver(bus, replace(scenario.load_observer, T_s=T_s))
        feedforward = LoadFeedforward(machine)
    voltage_scale = adaptation = None
    name = controller or scenario.controller
    nlp = name in REGISTRY and REGISTRY[name].nlp
    if nlp and scenario.nmpc.learn_voltage:
        voltage_scale = VoltageScale(machine, T_s)
    outer = make_outer_loop(scenario, controller, voltage_scale)
    if nlp and scenario.nmpc.adapt:
        adaptation = Adaptation(machine, T_s)
        cast("Nmpc", outer).use_estimates(adaptation)  # an NLP controller is an Nmpc
    elif not nlp and scenario.pi.adapt:  # [pi] adapt: the baselines allocate with it
        adaptation = Adaptation(machine, T_s)
        cast("PiBaseline", outer).use_estimates(adaptation)  # the others are PiBaselines
    if nlp and feedforward is not None:  # its transient starts from the references in force
        cast("Nmpc", outer).use_feedforward(feedforward)
    current_loop = make_current_loop(scenario)
    if adaptation is not None:  # the current loop decouples with the learnt machine too,
        adaptation.decouple(current_loop)  # and the estimator takes its compensation off
    return DriveController(
        machine,
        bus,
        current_loop,
        outer,
        Protection(scenario.protection, machine, bus, T_s),
        T_s,
        observer,
        feedforward,
        voltage_scale,
        adaptation,
    )


def run_scenario(
    scenario: Scenario,
    controller: str | None = None,
    progress: Callable[[float], None] | None = None,
    waveform_window: tuple[float, float] | None = None,
    record_every: int = 1,
) -> SimResult:
    """Simulate the scenario in closed loop with its Python board (``make_board``;
    ``controller`` overrides the scenario's outer controller).

    See ``run_with`` for the plant, the records and the start-up check.
    """
    return run_with(
        scenario, make_board(scenario, controller), progress, waveform_window, record_every
    )


def run_with(
    scenario: Scenario,
    board: Board,
    progress: Callable[[float], None] | None = None,
    waveform_window: tuple[float, float] | None = None,
    record_every: int = 1,
) -> SimResult:
    """Simulate the scenario in closed loop with ``board`` (the Python one, or another
    implementation behind the same face, e.g. the exported C controller).

    The plant is built from what it is (``plant_machine``, ``plant_bus``); the board
    sees what the scenario's sensors report.

    On the switching model the switching intervals are recorded (``SimResult.switching``)
    over the windows the metrics read (``metrics.switching_windows``) and over
    ``waveform_window`` (s, s): the record's memory is that of these windows.
    ``record_every`` K keeps every K-th inner sample in ``SimResult.data``.
    A first load the machine cannot deliver raises ``InfeasibleOperatingPoint`` before
    the run.
    """
    if scenario.initial_state == "steady":
        check_initial_operating_point(scenario)
    windows = [
        *switching_windows(scenario.load.event_times, scenario.duration),
        *([waveform_window] if waveform_window is not None else []),
    ]
    return simulate(
        make_plant(scenario),
        Sensors(scenario.sensors, scenario.current_loop.T_s),
        board,
        Profile(scenario.speed.rpm, scenario.load),
        scenario.duration,
        start=None if scenario.start_v_dc is None else StartState(0.0, scenario.start_v_dc),
        recording=Recording(record_every, scenario.model == "switching", windows),
        progress=progress,
    )
