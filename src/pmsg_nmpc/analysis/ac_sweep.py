"""The time-domain side of the stability analysis: steady states, AC sweeps, small steps.

Everything here runs the simulator (``sim.loop.simulate``) with the scenario's board
(``sim.build.make_board``) and the averaged plant; the perturbations are composed from
the outside, without touching the loop:

- ``InjectingPlant`` wraps a plant and counts its intervals; ``InjectedLoad`` is the load
  whose current is the base load's plus the injection of the current interval, so the
  plant integrates it and the load-current sensor measures it (held over each inner
  interval, as a load converter's current is between two samples of the board);
- ``OuterProbe`` wraps the board's outer controller: it adds e to the v_dc the outer
  controller reads and records what it read and the true v_dc (the loop broken at the
  outer controller's input);
- ``FilteredLoadPlant`` is the averaged plant with a constant-power load behind an LC
  input filter (two more states); its ``TerminalCurrent`` load reports the filter's
  current, which is what the load-current sensor then measures.

An AC sweep injects a multisine: tones at odd multiples of f_grid (1 Hz: a one-second
window), chosen so that no tone sits on another's alias about the outer sampler
(k f_s,o ± f), with random phases; after a settling time the periodic steady state is
Fourier-analysed over a window of whole periods of every tone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from pmsg_nmpc.analysis.linearise import (
    BusLoad,
    OperatingPoint,
    current_loop_state,
    filter_derivative,
    outer_state,
)
from pmsg_nmpc.control.board import StartState
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.averaged import AveragedPlant, averaged_derivative
from pmsg_nmpc.plant.loads import ConstantCurrentLoad, ConstantPowerLoad, Load, LoadProfile
from pmsg_nmpc.plant.rk4 import rk4
from pmsg_nmpc.plant.sensors import Sensors
from pmsg_nmpc.plant.switching import SwitchingPlant
from pmsg_nmpc.sim.build import make_board, make_plant
from pmsg_nmpc.sim.loop import Profile, simulate
from pmsg_nmpc.sim.result import COLUMNS
from pmsg_nmpc.sim.scenario import Scenario

_V, _IL = COLUMNS.index("v_dc"), COLUMNS.index("i_load")


class InjectingPlant:
    """A plant whose load gets a current injection: ``injection[k]`` (A) is drawn over the
    k-th interval the plant is advanced (0 beyond the array). It remembers the last state
    it returned (``x_last``)."""

    def __init__(self, plant, injection: np.ndarray | None = None) -> None:
        self.plant = plant
        self.machine, self.bus = plant.machine, plant.bus
        self.injection = np.zeros(0) if injection is None else np.asarray(injection, float)
        self.count = 0
        self.x_last: np.ndarray | None = None

    def now(self) -> float:
        k = self.count
        return float(self.injection[k]) if k < self.injection.size else 0.0

    def advance(self, x, d_dq, theta, omega_r, load_current, dt, gates_on=True):
        base = getattr(load_current, "__self__", None)
        if isinstance(base, InjectedLoad) and isinstance(base.base, ConstantCurrentLoad):
            # the compiled step knows a constant current: the base plus this interval's
            load_current = ConstantCurrentLoad(base.base.current_A + self.now()).current
        x = self.plant.advance(x, d_dq, theta, omega_r, load_current, dt, gates_on)
        self.count += 1
        self.x_last = np.array(x, dtype=float)
        return x


@dataclass(frozen=True)
class InjectedLoad:
    """The base load plus the injection of the plant's current interval (A)."""

    base: ConstantCurrentLoad | ConstantPowerLoad
    plant: InjectingPlant

    def current(self, v_dc: float) -> float:
        return self.base.current(v_dc) + self.plant.now()


class OuterProbe:
    """The board's outer controller, reading v_dc + e[n] at its n-th call (0 beyond the
    array); ``seen`` and ``true`` record what it read and the true v_dc (V)."""

    def __init__(self, outer, e: np.ndarray) -> None:
        self.outer, self.e = outer, np.asarray(e, dtype=float)
        self.T_s = outer.T_s
        self.seen: list[float] = []
        self.true: list[float] = []

    def reset(self) -> None:
        self.outer.reset()

    def step(self, v_dc: float, i_L: float, omega_r: float):
        n = len(self.seen)
        v = v_dc + (float(self.e[n]) if n < self.e.size else 0.0)
        self.seen.append(v)
        self.true.append(v_dc)
        return self.outer.step(v, i_L, omega_r)


# Outer samples over which the tuned NMPC's gain on the switching plant is averaged
# (``linearise.outer_linear``): 50 ms, many periods of the ripple's pattern at the outer
# samples (its beat of the sixth harmonic of the electrical frequency against 2 kHz).
RIPPLE_SAMPLES = 100
# The switching loop starts from the averaged steady state and settles at its own
# (mV and tens of mA away) within this time (s): five of the tuned NMPC's slowest
# time constants; the visits are its last RIPPLE_SAMPLES outer samples.
SWITCHING_SETTLE_S = 0.1


class OuterRecorder:
    """The board's outer controller, recording the inputs of each call: (v_dc, i_L, its
    state before the step) in ``inputs``."""

    def __init__(self, outer) -> None:
        self.outer = outer
        self.T_s = outer.T_s
        self.inputs: list[np.ndarray] = []

    def reset(self) -> None:
        self.outer.reset()

    def step(self, v_dc: float, i_L: float, omega_r: float):
        self.inputs.append(np.array([v_dc, i_L, *outer_state(self.outer)]))
        return self.outer.step(v_dc, i_L, omega_r)


class FilteredLoadPlant:
    """The averaged plant with a constant-power load ``power`` (W) behind an LC input
    filter. The simulator's state is the plant's (v_dc, i_d, i_q); this plant keeps the
    filter's (i_f, v_f) between calls (``filter_state``), from the filter's steady state
    at the first call's v_dc (a 5-state x sets it instead). RK4 with ``substeps`` per
    interval on the five states (the averaged plant's step); its ``terminal`` load
    reports the filter's current. With the gates off the bridge is the averaged plant's
    diode rectifier over the interval with the filter's current held, then the filter
    with v_dc held."""

    substeps = 2

    def __init__(self, machine: MachineParams, bus: BusParams, load: BusLoad) -> None:
        if load.input_filter is None or load.power_W is None:
            raise ParameterError("FilteredLoadPlant needs a constant-power load with a filter")
        self.machine, self.bus, self.load = machine, bus, load
        self._diodes = AveragedPlant(machine, bus)
        self.i_f = float(load.equilibrium(bus.v_ref)[0])
        self.filter_state: np.ndarray | None = None

    def advance(self, x, d_dq, theta, omega_r, load_current, dt, gates_on=True):
        x = np.asarray(x, dtype=float)
        if x.size == 5:
            self.filter_state = x[3:].copy()
        elif self.filter_state is None:
            self.filter_state = self.load.equilibrium(float(x[0]))
        x = np.concatenate([x[:3], self.filter_state])
        f, power, m, bus = self.load.input_filter, self.load.power_W, self.machine, self.bus
        assert f is not None and power is not None
        if gates_on:

            def h(s: np.ndarray) -> np.ndarray:
                d3 = averaged_derivative(s[:3], d_dq, omega_r, s[3], m, bus)
                di, dv = filter_derivative(s[3], s[4], s[0], power, f)
                return np.array([d3[0], d3[1], d3[2], di, dv])

            out = rk4(h, x, dt, self.substeps)
        else:
            i_f = float(x[3])
            head = self._diodes.advance(x[:3], d_dq, theta, omega_r, lambda v: i_f, dt, False)

            def g(s: np.ndarray) -> np.ndarray:
                return np.array(filter_derivative(s[0], s[1], float(head[0]), power, f))

            out = np.concatenate([head, rk4(g, x[3:], dt, self.substeps)])
        self.filter_state = out[3:]
        self.i_f = float(out[3])
        return out[:3]


@dataclass(frozen=True)
class TerminalCurrent:
    """The load a ``FilteredLoadPlant`` shows the simulator: the filter's current (A).
    The simulator asks it at each sample for the segment in force, so it also sets the
    plant's load (a step of the load's power is a step between two of these)."""

    plant: FilteredLoadPlant
    load: BusLoad

    def current(self, v_dc: float) -> float:
        self.plant.load = self.load
        return self.plant.i_f


def ideal_sensors(scenario: Scenario) -> Sensors:
    if not scenario.sensors.is_ideal:
        raise ParameterError(
            "the stability analysis needs ideal sensors (no noise, offset, filter or ADC): "
            "remove the scenario's [sensors] table"
        )
    return Sensors(scenario.sensors, scenario.current_loop.T_s)


def _whole_periods(duration: float, T_s_outer: float) -> float:
    return max(round(duration / T_s_outer), 1) * T_s_outer


def steady_state(
    scenario: Scenario,
    controller: str,
    load: BusLoad,
    speed_rpm: float,
    settle_s: float = 0.02,
    previous: OperatingPoint | None = None,
) -> OperatingPoint:
    """The closed loop's steady state with ``load``: the scenario's board run on the
    averaged plant (the switching plant on the switching model, for at least
    ``SWITCHING_SETTLE_S``, recording the outer controller's inputs) with the load's
    steady terminal current drawn as a constant current (the same steady state, with or
    without a filter, and one that exists even where the loop with the load would be
    unstable) for the simulator's pre-rolls and ``settle_s``;
    the board as it ends, at the start of an outer sample, with the filter's steady state
    appended to the plant's.

    From ``previous`` (a steady state of the same board at another load, e.g. the last
    point of a scan) the run continues from its state instead, its outer controller
    warm, for ``settle_s`` (no pre-roll)."""
    i0 = load.dc_current(scenario.plant_bus.v_ref)
    model = settling_plant(scenario)
    plant = InjectingPlant(model)
    start = None
    if previous is None:
        board = make_board(scenario, controller)
    else:
        board = previous.board
        x0 = previous.x
        c = current_loop_state(board.current_loop)  # type: ignore[arg-type]
        d = (float(c[4]), float(c[5]))
        start = StartState(
            0.0, float(x0[0]), (float(x0[1]), float(x0[2])), d, board._i_ref, True, True
        )
    recorder = None
    if isinstance(model, SwitchingPlant):  # the inputs the ripple makes it visit
        settle_s = max(settle_s, SWITCHING_SETTLE_S)
        recorder = OuterRecorder(board.outer)
        board.outer = recorder  # type: ignore[assignment]
    try:
        simulate(
            plant,
            ideal_sensors(scenario),
            board,
            Profile(lambda t: speed_rpm, LoadProfile.constant(ConstantCurrentLoad(i0))),
            _whole_periods(settle_s, board.T_s_outer),
            start=start,
        )
    finally:
        if recorder is not None:
            board.outer = recorder.outer
    visits = None if recorder is None else np.array(recorder.inputs[-RIPPLE_SAMPLES:])
    assert plant.x_last is not None
    x = plant.x_last
    x = np.concatenate([x, load.equilibrium(float(x[0]))])
    omega = scenario.plant_machine.omega_r(speed_rpm)
    m, bus = scenario.plant_machine, scenario.plant_bus
    return OperatingPoint(x, board, omega, load, m, bus, model, visits)


def settling_plant(scenario: Scenario) -> AveragedPlant | SwitchingPlant:
    """The plant a steady state is found on: the switching plant on the switching model
    (its loop settles at its own point), else the averaged plant."""
    plant = make_plant(scenario)
    if type(plant) is SwitchingPlant:  # not a saturated one: linearise does not know it
        return plant
    return AveragedPlant(scenario.plant_machine, scenario.plant_bus)


# --- multisine sweeps ---


def sweep_tones(f_lo: float, f_hi: float, n: int, f_grid: float, f_outer: float) -> np.ndarray:
    """About ``n`` log-spaced tones (Hz) from f_lo to f_hi at odd multiples of f_grid, none
    on another's (or its own) alias k f_outer ± f.

    Odd multiples only: every even-order distortion product (sums and differences of two
    tones, their doubles; the tuned NMPC's kink at its steady state is such a
    nonlinearity) falls on an even multiple, a bin that carries no tone."""
    if not (0 < f_lo < f_hi and n >= 2 and f_grid > 0):
        raise ParameterError(f"frequencies {f_lo} {f_hi} {n}: need 0 < A < B and N ≥ 2")
    wanted = np.geomspace(f_lo, f_hi, n) / f_grid
    odd = np.unique(2 * np.floor(np.maximum(wanted, 1.0) / 2).astype(int) + 1)
    period = round(f_outer / f_grid)  # aliases of m: k period ± m
    taken: set[int] = set()
    chosen: list[int] = []
    k_max = int(np.max(odd)) // period + 2
    for m in odd:
        m = int(m)
        while m in taken or m in chosen:
            m += 2
        chosen.append(m)
        for k in range(0, k_max + 1):
            for a in (period * k - m, period * k + m):
                if a > 0:
                    taken.add(a)
    return np.array(sorted(set(chosen)), dtype=float) * f_grid


def tone_amplitudes(tones: np.ndarray, amplitude: float, boost_below_Hz: float) -> np.ndarray:
    """Each tone's amplitude: ``amplitude``, raised as boost_below_Hz / f below
    ``boost_below_Hz`` (at most tenfold), where the response is smallest (the loops'
    integrators hold the bus there) and would otherwise drown in the run's residuals."""
    return amplitude * np.clip(boost_below_Hz / np.asarray(tones, dtype=float), 1.0, 10.0)


def multisine(
    tones: np.ndarray, amplitudes: np.ndarray, t: np.ndarray, seed: int = 1
) -> np.ndarray:
    """Σ a sin(2π f t + φ) with random phases φ (fixed seed): the injection."""
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2.0 * math.pi, len(tones))
    return np.sin(2.0 * math.pi * np.outer(t, tones) + phases) @ np.asarray(amplitudes, float)


def fourier(signal: np.ndarray, tones: np.ndarray, T: float) -> np.ndarray:
    """The complex amplitude of each tone in ``signal`` sampled every T (s), over a window
    of whole periods of every tone."""
    k = np.arange(signal.size)
    basis = np.exp(-2j * math.pi * np.outer(tones, k) * T)
    return basis @ (signal - signal.mean()) * (2.0 / signal.size)


# Amplitudes per tone (raised below ``boost_below_Hz``). Small: on the switching model
# the ripple at the outer samples (±2 mV at 43.5 kW) dithers the tuned NMPC across its
# kink, and a sweep whose own signal there is larger meets another gain (measured at
# 43.5 kW below 300 Hz: 1.37 dB off at 0.02 A a tone, 0.64 at 0.005, 0.14 at 0.002; the
# loop gain 1.63 dB at 0.01 V, 0.12 at 0.001). On the averaged model the answer does not
# change with them (its kinks sit at the point: the error is homogeneous in the signal).
CURRENT_AMPLITUDE_A = 0.002
LOOP_GAIN_AMPLITUDE_V = 0.001


@dataclass(frozen=True)
class SweepSettings:
    """A multisine sweep: tones from ``f_lo`` to ``f_hi`` (Hz), about ``n`` of them on the
    grid 1/``window_s``; ``amplitude`` per tone (A for a current injection, V for one at
    the outer controller's input, ``LOOP_GAIN_AMPLITUDE_V``; raised below
    ``boost_below_Hz``, ``tone_amplitudes``), ``settle_s`` (s) before the window; the
    tones below ``split_Hz`` are swept in a run of their own (``tone_groups``; 0: all in
    one)."""

    f_lo: float = 1.0
    f_hi: float = 2000.0
    n: int = 40
    window_s: float = 1.0
    settle_s: float = 0.25
    amplitude: float = CURRENT_AMPLITUDE_A
    boost_below_Hz: float = 20.0
    split_Hz: float = 20.0


def tone_groups(tones: np.ndarray, split_Hz: float) -> list[np.ndarray]:
    """The tones swept together: those below ``split_Hz`` in one run, the rest in another
    (one run if either is empty).

    Apart because the outer controllers are not smooth at every steady state (the tuned
    NMPC's kinks, the voltage limit): odd-order intermodulation of odd tones lands on odd
    bins, and below a few Hz, where the integrators make the response smallest, the
    products of the higher tones are a tenth of the tone's own response (measured: 7 µV
    at 1 Hz against 71 µV, the tuned NMPC at 81 kW; docs/stability.md)."""
    low = tones < split_Hz
    return [g for g in (tones[low], tones[~low]) if g.size]


def impedance_sweep(
    scenario: Scenario, controller: str, load: BusLoad, speed_rpm: float, settings: SweepSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Z_out (Ω) at the tones (Hz) measured on the simulation of the scenario's plant
    model (averaged or switching): a multisine current drawn at
    the bus terminals on top of the load's steady current (a constant current: the source
    alone), Z_out = -V̂_dc / Î_terminal from the recorded v_dc and load current; one run
    per group of tones (``tone_groups``)."""
    f_outer = 1.0 / scenario.nmpc.T_s
    tones = sweep_tones(settings.f_lo, settings.f_hi, settings.n, 1 / settings.window_s, f_outer)
    z = [
        _impedance_run(scenario, controller, load, speed_rpm, settings, group)
        for group in tone_groups(tones, settings.split_Hz)
    ]
    return tones, np.concatenate(z)


def _impedance_run(
    scenario: Scenario,
    controller: str,
    load: BusLoad,
    speed_rpm: float,
    settings: SweepSettings,
    tones: np.ndarray,
) -> np.ndarray:
    board = make_board(scenario, controller)
    T_s = board.T_s
    duration = _whole_periods(settings.settle_s + settings.window_s, board.T_s_outer)
    plant = InjectingPlant(make_plant(scenario))
    n_total = round(duration / T_s) + 10 * board.ratio + round(0.02 / T_s)
    amplitudes = tone_amplitudes(tones, settings.amplitude, settings.boost_below_Hz)
    plant.injection = multisine(tones, amplitudes, np.arange(n_total) * T_s)
    base = ConstantCurrentLoad(load.dc_current(scenario.plant_bus.v_ref))
    result = simulate(
        plant,
        ideal_sensors(scenario),
        board,
        Profile(lambda t: speed_rpm, LoadProfile.constant(cast(Load, InjectedLoad(base, plant)))),
        duration,
    )
    n_win = round(settings.window_s / T_s)
    data = result.data[-n_win:]
    V = fourier(data[:, _V], tones, T_s)
    current = fourier(data[:, _IL], tones, T_s)
    return -V / current


def loop_gain_sweep(
    scenario: Scenario, controller: str, load: BusLoad, speed_rpm: float, settings: SweepSettings
) -> tuple[np.ndarray, np.ndarray]:
    """The v_dc loop's gain at the tones (Hz, below the outer Nyquist frequency) measured
    on the simulation with the load on the bus: a multisine e added to the v_dc the outer
    controller reads, T = -Ŷ/X̂ with y the true v_dc and x = y + e at the outer samples;
    one run per group of tones (``tone_groups``)."""
    f_outer = 1.0 / scenario.nmpc.T_s
    f_hi = min(settings.f_hi, 0.5 * f_outer * 0.98)
    tones = sweep_tones(settings.f_lo, f_hi, settings.n, 1 / settings.window_s, f_outer)
    gains = [
        _loop_gain_run(scenario, controller, load, speed_rpm, settings, group)
        for group in tone_groups(tones, settings.split_Hz)
    ]
    return tones, np.concatenate(gains)


def _loop_gain_run(
    scenario: Scenario,
    controller: str,
    load: BusLoad,
    speed_rpm: float,
    settings: SweepSettings,
    tones: np.ndarray,
) -> np.ndarray:
    board = make_board(scenario, controller)
    duration = _whole_periods(settings.settle_s + settings.window_s, board.T_s_outer)
    n_calls = round((duration + 0.25) / board.T_s_outer) + 1000
    amplitudes = tone_amplitudes(tones, settings.amplitude, settings.boost_below_Hz)
    probe = OuterProbe(
        board.outer, multisine(tones, amplitudes, np.arange(n_calls) * board.T_s_outer)
    )
    board.outer = probe  # type: ignore[assignment]
    bus_load, plant = _simulated_load(scenario, load)
    simulate(
        plant,
        ideal_sensors(scenario),
        board,
        Profile(lambda t: speed_rpm, LoadProfile.constant(bus_load)),
        duration,
    )
    n_win = round(settings.window_s / board.T_s_outer)
    seen, true = np.array(probe.seen[-n_win:]), np.array(probe.true[-n_win:])
    Y, X = fourier(true, tones, board.T_s_outer), fourier(seen, tones, board.T_s_outer)
    return -Y / X


def _simulated_load(scenario: Scenario, load: BusLoad, plant=None):
    """The load object and plant (``plant`` if given) of a time-domain run with ``load``
    on the bus."""
    m, bus = scenario.plant_machine, scenario.plant_bus
    if load.input_filter is not None:
        if plant is None:
            plant = FilteredLoadPlant(m, bus, load)
        return TerminalCurrent(plant, load), plant
    plant = make_plant(scenario) if plant is None else plant
    if load.power_W is not None:
        return ConstantPowerLoad(load.power_W), plant
    return ConstantCurrentLoad(load.current_A), plant


def run_with_load(
    scenario: Scenario,
    controller: str,
    load: BusLoad,
    speed_rpm: float,
    duration: float,
    step_to: BusLoad | None = None,
    t_step: float = 0.005,
) -> np.ndarray:
    """A time-domain run with ``load`` on the bus from the simulator's steady start,
    stepping at ``t_step`` (s) to ``step_to`` (the same kind of load) if given: the
    recorded (t, v_dc) (s, V)."""
    schedule = [(0.0, load)] + ([] if step_to is None else [(t_step, step_to)])
    return run_with_schedule(scenario, controller, schedule, speed_rpm, duration)


def run_with_schedule(
    scenario: Scenario,
    controller: str,
    schedule: list[tuple[float, BusLoad]],
    speed_rpm: float,
    duration: float,
) -> np.ndarray:
    """A time-domain run whose load is ``schedule[k][1]`` from ``schedule[k][0]`` (s; the
    first at 0, all of one kind: constant currents, or constant powers with the same
    filter), from the simulator's steady start with the first: the recorded (t, v_dc)."""
    board = make_board(scenario, controller)
    first, plant = _simulated_load(scenario, schedule[0][1])
    segments = [(0.0, first)]
    for t, load in schedule[1:]:
        segments.append((t, _simulated_load(scenario, load, plant)[0]))
    profile = LoadProfile(tuple((t, cast(Load, seg)) for t, seg in segments))
    result = simulate(
        plant, ideal_sensors(scenario), board, Profile(lambda t: speed_rpm, profile), duration
    )
    return result.data[:, [0, _V]]


def run_from(
    op: OperatingPoint,
    scenario: Scenario,
    schedule: list[tuple[float, BusLoad]],
    duration: float,
) -> np.ndarray:
    """A time-domain run on the averaged plant from the steady state ``op`` (its board,
    which carries on warm, and its plant state; the filter, if any, at its steady state)
    with the loads of ``schedule`` (as ``run_with_schedule``), at the point's speed: the
    recorded (t, v_dc) (s, V). It starts where the linearisation was taken, so a small
    kick tests the small-signal answer itself (no climb from another load)."""
    board, x0 = op.board, op.x
    c = current_loop_state(board.current_loop)  # type: ignore[arg-type]
    start = StartState(
        0.0,
        float(x0[0]),
        (float(x0[1]), float(x0[2])),
        (float(c[4]), float(c[5])),
        board._i_ref,
        True,
        True,
    )
    first, plant = _simulated_load(scenario, schedule[0][1])
    segments = [(0.0, first)]
    for t, load in schedule[1:]:
        segments.append((t, _simulated_load(scenario, load, plant)[0]))
    profile = LoadProfile(tuple((t, cast(Load, seg)) for t, seg in segments))
    speed = op.machine.speed_rpm(op.omega_r)
    result = simulate(
        plant,
        ideal_sensors(scenario),
        board,
        Profile(lambda t: speed, profile),
        duration,
        start=start,
    )
    return result.data[:, [0, _V]]


def fit_modes(t: np.ndarray, y: np.ndarray, order: int) -> np.ndarray:
    """The poles (continuous, 1/s) of a sum of ``order`` damped exponentials fitted to the
    samples y(t) (uniformly spaced), by the matrix-pencil method: an estimate that uses
    the response only."""
    T = float(t[1] - t[0])
    n = y.size
    L = n // 2
    Y = np.array([y[i : i + L + 1] for i in range(n - L)])
    U, s, Vh = np.linalg.svd(Y, full_matrices=False)
    V = Vh[:order].conj().T
    V1, V2 = V[:-1], V[1:]
    z = np.linalg.eigvals(np.linalg.pinv(V1) @ V2)
    return np.log(z.astype(complex)) / T


def step_response(
    scenario: Scenario,
    controller: str,
    load: BusLoad,
    speed_rpm: float,
    step_A: float,
    duration: float,
    t_step: float = 0.005,
) -> np.ndarray:
    """(t, v_dc) with a small step ``step_A`` (A) of a constant-current load at ``t_step``
    from the steady state at the load's steady current (the source alone)."""
    i0 = load.dc_current(scenario.plant_bus.v_ref)
    return run_with_load(
        scenario,
        controller,
        BusLoad(current_A=i0),
        speed_rpm,
        duration,
        step_to=BusLoad(current_A=i0 + step_A),
        t_step=t_step,
    )
