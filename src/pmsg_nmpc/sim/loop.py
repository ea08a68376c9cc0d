"""The closed-loop simulator: it couples a plant, its sensors and a board.

Every inner sample (the board's ``T_s``, 25 µs) the sensors measure the plant, the board
(``control.board``: the whole drive controller, whose face is ``start`` and ``step``)
returns the duty its PWM applies over the next interval, and the plant is advanced over
it with the duty held. The simulator keeps time, the plant's state, the records and the
end-of-run checks; the multi-rate schedule, protection, observers and both control loops
are the board's.

Timing conventions: all measurements are taken at the sample instants; the plant's speed
is sampled once per outer period and held (it is mechanical, slow); the load in force
over an interval is the one at its midpoint (so an event at t = 0.04 s acts from the
sample at 0.04 s on).

Start-up: a run starts in the closed-loop steady state of its initial load. The board's
outer controller is first run on the reduced model (``run_reduced_loop``, the one
adapter between a board and a model other than the plant) for ``PREROLL_REDUCED_S`` (its
slow integral state settles); the plant then starts from the reduced loop's last bus
voltage with the currents at the last references and the duty that holds them
(``steady_state_duty``), and the whole loop runs on it for ``PREROLL_FULL_S``. Both
pre-rolls are discarded and the recorded run starts at t = 0. A run can instead start
from an explicit ``StartState`` (a pre-charged bus, or a current-loop step test).

Sampling inside the period: a board whose ``sample_delay`` t_s > 0 (its ADC triggered
t_s after the carrier peak; a dead-time compensation's t_d/2) is given the plant's state
at kT_s + t_s (``SwitchingPlant.sample``). Period k is then integrated before sample k
with the duty the board left for it at sample k−1 (``board.d_next``: with the one-sample
delay it is known then) and the gate state of that sample, so a trip and a restart
take effect from the next period. A row then records the state at the sample instant;
the angle the sensors see is the rotor's at the period's start, from which the board's
modulation angle is advanced as before.

Regulation lost: when v_dc leaves [v_min, v_max] the time is recorded. The run goes on
after that, and after a trip (the gates off: the diodes conduct while the back-EMF is
above the bus, otherwise nothing flows) until its end, or until a stop named in
``SimResult.end_reason``: v_dc not finite, or, with the gates on, the bus below the floor
``V_FLOOR_FRACTION · v_min`` (once it has been inside its bounds: a start-up from a
discharged bus is not stopped) or above the ceiling ``V_CEILING_FRACTION · v_max``, where
a drive whose protection is off has lost the bus. The sample a run ends at is recorded,
so the extremes include it.
"""

from __future__ import annotations

import bisect
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, cast

import numpy as np

from pmsg_nmpc.control.board import Board, StartState, outer_ratio
from pmsg_nmpc.control.outer import OuterController, OuterStats
from pmsg_nmpc.errors import WiringError
from pmsg_nmpc.native import kernels
from pmsg_nmpc.params import BusParams, MachineParams, ParameterError
from pmsg_nmpc.plant.bus import reduced_bus_derivative
from pmsg_nmpc.plant.loads import (
    NO_LOAD,
    Load,
    LoadProfile,
    ParallelLoads,
    ResistiveLoad,
    has_lockout,
    switched_on,
)
from pmsg_nmpc.plant.machine import steady_state_duty
from pmsg_nmpc.plant.rk4 import rk4
from pmsg_nmpc.sim.result import COLUMNS, SimResult

logger = logging.getLogger("pmsg_nmpc")

if TYPE_CHECKING:
    from pmsg_nmpc.plant.sensors import Sensors
    from pmsg_nmpc.plant.switching import SwitchingRecord

PREROLL_REDUCED_S = 0.2
PREROLL_FULL_S = 0.01
# Steady start: over the last 2 ms of the full pre-roll the mean of v_dc moves by at most
# 0.5 V from the first half to the second (noisy sensors move it by tenths of a volt).
STEADY_CHECK_S = 2e-3
STEADY_DRIFT_V = 0.5
V_FLOOR_FRACTION = 0.5
V_CEILING_FRACTION = 1.25
# Recorded rows are written into the result array a block at a time: a block assignment
# costs ≈ 0.3 µs less per row than assigning each row (measured).
_ROW_BLOCK = 1024


class Plant(Protocol):
    """A plant model advanced over one inner interval with the duties held; with
    ``gates_on=False`` every switch is off and the bridge is a diode rectifier.
    ``machine`` and ``bus`` are what the plant is."""

    machine: MachineParams
    bus: BusParams

    def advance(
        self,
        x: np.ndarray,
        d_dq: tuple[float, float],
        theta: float,
        omega_r: float,
        load_current: Callable[[float], float],
        dt: float,
        gates_on: bool = True,
    ) -> np.ndarray: ...


class SamplingPlant(Plant, Protocol):
    """A plant that can sample inside a period (the switching model): ``sample`` is the
    state at ``sample_delay`` after the start of the last period it integrated."""

    sample_delay: float
    sample: np.ndarray


class RecordingPlant(Plant, Protocol):
    """A plant that can keep every switching interval of a window (the switching model)."""

    def start_recording(
        self, t_start: float, windows: Sequence[tuple[float, float]] | None = None
    ) -> None: ...

    def stop_recording(self) -> SwitchingRecord: ...


@dataclass(frozen=True)
class Profile:
    """What drives a run from outside: the mechanical speed ``speed_rpm(t)`` (rpm) and
    the DC load over time."""

    speed_rpm: Callable[[float], float]
    load: LoadProfile


@dataclass(frozen=True)
class Recording:
    """What a run keeps: every ``every``-th inner sample in ``SimResult.data`` (1: all);
    with ``switching`` the plant's (a ``RecordingPlant``) record of every switching
    interval of the run, or with ``windows`` ((start, end) in s) of the carrier periods
    that overlap them."""

    every: int = 1
    switching: bool = False
    windows: Sequence[tuple[float, float]] | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ParameterError(f"record_every = {self.every!r}: must be a whole number ≥ 1")


def simulate(
    plant: Plant,
    sensors: Sensors,
    board: Board,
    profile: Profile,
    duration: float,
    *,
    start: StartState | None = None,
    recording: Recording = Recording(),
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Couple ``plant``, ``sensors`` and ``board`` over ``profile`` for ``duration`` (s)
    after the discarded pre-rolls, one board sample (``board.T_s``) at a time.

    Every sample the sensors measure the plant, the board turns the measurement into the
    duty its PWM applies over the next interval (or turns the gates off), and the plant
    is advanced over it. The simulator keeps time, the plant's state, the records and
    the end-of-run checks; what the board does with the measurements is the board's.
    The plant's ``machine`` and ``bus`` set the pre-rolls' plant, the steady-state start
    and the bus bounds.

    ``start`` None starts the run in the steady state of the first load (the pre-rolls);
    a ``StartState`` starts the plant and the board from it at t = 0, without pre-roll
    (``StartState(0.0, v_dc)``: a bus pre-charged through the diodes, nothing flowing).
    ``progress(fraction)`` is called now and then with the fraction of the run done.
    """
    wall0 = time.perf_counter()
    machine, bus, T_s = plant.machine, plant.bus, board.T_s
    ratio = outer_ratio(board.T_s_outer, T_s)
    speed_rpm, load = profile.speed_rpm, profile.load
    record_every = recording.every
    n_run = round(duration / T_s)
    v_low, v_high = V_FLOOR_FRACTION * bus.v_min, V_CEILING_FRACTION * bus.v_max
    first_load = LoadProfile.constant(load.at(0.0))
    omega = machine.omega_r(speed_rpm(0.0))
    if start is None:
        # Pre-roll 1: the board's outer controller on the reduced model, at the first load
        # and speed; pre-roll 2 (n_pre samples) the whole loop from where it ended.
        n_pre = round(PREROLL_FULL_S / T_s / ratio) * ratio
        pre = run_reduced_loop(
            board.preroll_outer(), machine, bus, speed_rpm(0.0), first_load, PREROLL_REDUCED_S
        )
        v_dc = pre.v_dc_end
        if not math.isfinite(v_dc):  # the outer controller lost the bus on the reduced model
            return SimResult(
                data=np.empty((0, len(COLUMNS))),
                outer_stats=(),
                T_s_inner=T_s,
                T_s_outer=board.T_s_outer,
                duration=duration,
                event_times=tuple(t for t in load.event_times if t < duration),
                regulation_lost_at=0.0,
                ended_early=True,
                wall_time_s=time.perf_counter() - wall0,
                steady_start=False,
                record_every=record_every,
                end_reason="the bus collapsed in the reduced-model pre-roll",
            )
        i_ref = (float(pre.i_d_ref[-1]), float(pre.i_q_ref[-1]))
        d_start = steady_state_duty(i_ref[0], i_ref[1], omega, v_dc, machine)
        board.start(StartState(-n_pre * T_s, v_dc, i_ref, d_start, i_ref, True, True))
        x = np.array([v_dc, i_ref[0], i_ref[1]])
    else:
        n_pre = 0
        board.start(start)
        x = np.array([start.v_dc, start.i_dq[0], start.i_dq[1]], dtype=float)
    sensors.reset()
    rotate = not sensors.params.angle.is_ideal
    t_sample = float(getattr(board, "sample_delay", 0.0))
    sampled = t_sample > 0.0
    if sampled:  # the ADC inside the period: the plant samples there (module docstring)
        if board.delay != 1 or not hasattr(board, "d_next"):
            raise WiringError("a sample inside the period needs a board with delay 1 and d_next")
        if not hasattr(plant, "sample_delay"):
            raise WiringError(f"{type(plant).__name__} samples only at the carrier peak")
        cast(SamplingPlant, plant).sample_delay = t_sample
        d_period, gates_period = (start.d_dq if start is not None else d_start), True

    v_pre = np.full(n_pre, np.nan)  # v_dc over the full pre-roll: did it settle?
    data = np.full((-(-n_run // record_every), len(COLUMNS)), np.nan)
    rows: list[tuple] = []  # the rows since the last block was written into data
    n_rows = 0
    stats = []
    theta = 0.0
    lost_at = None
    ended_early = False
    end_reason: str | None = None
    in_band = start is None  # has the bus been inside [v_min, v_max] yet?
    report_every = max(n_run // 100, 1)
    starts = [s for s, _ in load.segments]
    # Bus devices with a state, sampled once per inner sample: the loads' undervoltage
    # lockouts (on from a steady start, off until charged from a given start) and the
    # brake chopper.
    chopper = load.chopper
    lockouts = chopper is not None or any(has_lockout(seg) for _, seg in load.segments)
    brake = None if chopper is None else ResistiveLoad(chopper.resistance_ohm)
    load_on, chopper_on = start is None, False
    v_min, v_max = bus.v_min, bus.v_max
    next_start = -math.inf  # the start of the next load segment (s)
    scheduled = first_load.at(0.0)  # the load the schedule gives (the pre-roll's first)
    for k in range(-n_pre, n_run):
        t = k * T_s
        if k % ratio == 0:  # speed is mechanical, slow: sampled once per outer period
            rpm = speed_rpm(max(t, 0.0))
            omega = machine.omega_r(rpm)
        if k >= 0 and t + 0.5 * T_s >= next_start:  # load.at(t_mid) where it changes
            j = max(bisect.bisect_right(starts, t + 0.5 * T_s) - 1, 0)
            scheduled = load.segments[j][1]
            next_start = starts[j + 1] if j + 1 < len(starts) else math.inf
        seg = scheduled
        if sampled:  # period k with the duty, gates and bus devices sample k-1 left for it
            if k == 0 and recording.switching:  # the record starts with period 0
                cast(RecordingPlant, plant).start_recording(0.0, recording.windows)
            on = seg if not lockouts else _devices(seg, load_on, chopper_on, brake)
            x_end = plant.advance(x, d_period, theta, omega, on.current, T_s, gates_period)
            x = cast(SamplingPlant, plant).sample
        v_dc, i_d, i_q = x.tolist()
        if k < 0:
            v_pre[k + n_pre] = v_dc
        inside = v_min <= v_dc <= v_max
        in_band = in_band or inside  # a start-up counts from the moment the bus is up
        if k >= 0 and lost_at is None and in_band and not inside:
            lost_at = t
        bus_load: Load | ParallelLoads = seg  # what the bus carries over the interval
        if lockouts:
            load_on = switched_on(seg, v_dc, load_on)
            if not load_on:
                seg = NO_LOAD
            bus_load = seg
            if chopper is not None and brake is not None:
                chopper_on = chopper.conducting(v_dc, chopper_on)
                if chopper_on:
                    bus_load = ParallelLoads((seg, brake))
        i_load = seg.current(v_dc)  # the loads' current: what the load sensor measures
        m = sensors.measure_dq((i_d, i_q), v_dc, i_load, theta, omega)
        d_apply, gates, i_ref_now, i_load_used, e_int, outer_stats = board.step(m)
        if sampled:  # this period's, and the duty the board leaves for the next one
            d_next = board.d_next  # type: ignore[attr-defined]
            d_apply, d_period, gates_period = d_period, d_next, gates
        # The run ends (after the board, its protection, has seen the sample, and with
        # the sample recorded) where the bus is gone.
        if v_low <= v_dc <= v_high:  # the common case: one test (False for NaN)
            pass
        elif not math.isfinite(v_dc):
            end_reason = "v_dc not finite"
        elif v_dc < v_low and gates and in_band:
            end_reason = (
                f"the bus below the floor {V_FLOOR_FRACTION:g} v_min = {v_low:.0f} V with "
                f"the gates on: v_dc {v_dc:.1f} V"
            )
        elif v_dc > v_high and gates:
            end_reason = (
                f"the bus above the ceiling {V_CEILING_FRACTION:g} v_max = {v_high:.0f} V "
                f"with the gates on: v_dc {v_dc:.1f} V"
            )
        if k < 0 and not gates:  # a trip in the pre-roll: the first load cannot be held
            end_reason = f"the protection tripped {-1e3 * t:.2f} ms before t = 0"
        if end_reason is not None:
            ended_early = True
            if lost_at is None:
                lost_at = max(t, 0.0)
            if k < 0:  # nothing of the pre-roll is recorded
                break
        if k >= 0 and outer_stats is not None:
            stats.append(outer_stats)
        if k == 0 and recording.switching and not sampled:
            cast(RecordingPlant, plant).start_recording(0.0, recording.windows)
        if k >= 0 and (k % record_every == 0 or ended_early):
            i_dq_m = m.i_dq
            rows.append((
                t, v_dc, e_int, i_d, i_q, i_ref_now[0], i_ref_now[1], d_apply[0],
                d_apply[1], theta, i_load, rpm, m.v_dc, i_dq_m[0], i_dq_m[1], i_load_used,
                float(gates),
            ))  # fmt: skip
            if len(rows) == _ROW_BLOCK:
                data[n_rows : n_rows + _ROW_BLOCK] = rows
                n_rows += _ROW_BLOCK
                rows = []
        if ended_early:
            break
        if k >= 0 and progress is not None and k % report_every == 0:
            progress(k / n_run)
        if sampled:  # the board modulates at its angle advanced by t_s as well
            angle = m.theta - theta if rotate else 0.0
            d_period = _rotate(d_period, angle + omega * t_sample)
            x = x_end
        else:
            if rotate:  # the modulator turns the duty into abc at the measured angle
                d_apply = _rotate(d_apply, m.theta - theta)
            x = plant.advance(x, d_apply, theta, omega, bus_load.current, T_s, gates_on=gates)
        theta = (theta + omega * T_s) % (2.0 * math.pi)
    if rows:
        data[n_rows : n_rows + len(rows)] = rows
    if progress is not None:
        progress(1.0)
    started = recording.switching and len(stats) > 0
    record = cast(RecordingPlant, plant).stop_recording() if started else None
    kept = data[: int(np.sum(np.isfinite(data[:, 0])))]
    steady = None if start is not None else _settled(v_pre, bus, round(STEADY_CHECK_S / T_s))
    if steady is False and len(kept):
        logger.warning(
            "the run does not start in steady state: v_dc = %.1f V at t = 0 (v_ref = %g V) "
            "after the pre-roll (%g s reduced, %g s full loop): too short for this bus, or "
            "the controller does not hold the first load",
            kept[0, 1],
            bus.v_ref,
            PREROLL_REDUCED_S,
            PREROLL_FULL_S,
        )
    return SimResult(
        data=kept,
        outer_stats=tuple(stats),
        T_s_inner=T_s,
        T_s_outer=board.T_s_outer,
        duration=duration,
        event_times=tuple(t for t in load.event_times if t < duration),
        regulation_lost_at=lost_at,
        ended_early=ended_early,
        end_reason=end_reason,
        wall_time_s=time.perf_counter() - wall0,
        steady_start=steady,
        trips=board.trips,
        switching=record,
        record_every=record_every,
    )


def _devices(
    seg: Load, load_on: bool, chopper_on: bool, brake: Load | None
) -> Load | ParallelLoads:
    """What the bus carries with the loads' lockouts and the brake chopper as last found."""
    if not load_on:
        seg = NO_LOAD
    return ParallelLoads((seg, brake)) if chopper_on and brake is not None else seg


def _rotate(d: tuple[float, float], angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * d[0] - s * d[1], s * d[0] + c * d[1]


def _settled(v_pre: np.ndarray, bus: BusParams, n_last: int) -> bool:
    """True if v_dc ends the pre-roll within ±1 % of v_ref and its mean moves by at most
    ``STEADY_DRIFT_V`` between the two halves of its last ``n_last`` samples (means, so
    that measurement noise fed back into the loop does not count as drift)."""
    tail = v_pre[-n_last:]
    if not np.isfinite(tail).all():
        return False
    first, second = np.mean(tail[: n_last // 2]), np.mean(tail[n_last // 2 :])
    return bool(
        abs(second - bus.v_ref) <= 0.01 * bus.v_ref and abs(second - first) <= STEADY_DRIFT_V
    )


@dataclass(frozen=True)
class ReducedLoopResult:
    """Trajectory of an outer controller on the reduced model, one row per outer sample.

    t (s), v_dc (V), i_d_ref and i_q_ref (A), i_load (A) at each sample, the
    controller's stats of every step, and the bus voltage after the last step, v_dc_end (V).
    """

    t: np.ndarray
    v_dc: np.ndarray
    i_d_ref: np.ndarray
    i_q_ref: np.ndarray
    i_load: np.ndarray
    stats: tuple[OuterStats, ...]
    v_dc_end: float


def run_reduced_loop(
    controller: OuterController,
    machine: MachineParams,
    bus: BusParams,
    speed_rpm: float,
    load: LoadProfile,
    duration: float,
    v_dc0: float | None = None,
    substeps: int = 20,
) -> ReducedLoopResult:
    """Close the loop of an outer controller around the reduced model (eq. vdcsimp).

    The controller is called every ``controller.T_s`` (s) from the state it is in; its
    references are applied at once (the inner loop is taken as instantaneous) and held
    while the bus is integrated with ``substeps`` RK4 steps. The bus starts at ``v_dc0``
    (V, default v_ref). Where it collapses (v_dc ≤ 0) the loop stops: ``v_dc_end`` is NaN.
    """
    T_s = controller.T_s
    omega_r = machine.omega_r(speed_rpm)
    n = int(round(duration / T_s))
    v = bus.v_ref if v_dc0 is None else v_dc0
    rows = np.zeros((n, 5))
    stats = []
    # The bus over each period in C (kernels.c, the same operations as the Python step
    # below, which runs for a load the kernels do not know and at a zero bus).
    lib = kernels.library()
    if lib is not None:
        ffi = kernels.ffi()
        plant = ffi.new(
            "double[6]", [machine.r_s, machine.L_d, machine.L_q, machine.lambda_m, bus.R, bus.C]
        )
        v_c = ffi.new("double[1]")
    for k in range(n):
        t = k * T_s
        seg = load.at(t)
        i_load = seg.current(v)
        i_d, i_q, st = controller.step(v, i_load, omega_r)
        rows[k] = (t, v, i_d, i_q, i_load)
        stats.append(st)
        done = False
        if lib is not None and (known := kernels.kernel_load(seg.current)) is not None:
            v_c[0] = v
            args = (plant, v_c, i_d, i_q, omega_r, *known, T_s, substeps)
            done = lib.pmsg_reduced_bus_advance(*args) == 0
            if done:
                v = v_c[0]
        if not done:

            def f(x, i_d=i_d, i_q=i_q, seg=seg):
                return reduced_bus_derivative(x, i_d, i_q, omega_r, seg.current(x), machine, bus)

            try:
                v = rk4(f, v, T_s, substeps)
            except ZeroDivisionError:  # a stage of the step at v_dc = 0: the bus is gone
                v = 0.0
        if not v > 0.0:  # the bus collapsed (or is not a number): nothing to go on from
            rows, v = rows[: k + 1], math.nan
            break
    return ReducedLoopResult(
        t=rows[:, 0].copy(),
        v_dc=rows[:, 1].copy(),
        i_d_ref=rows[:, 2].copy(),
        i_q_ref=rows[:, 3].copy(),
        i_load=rows[:, 4].copy(),
        stats=tuple(stats),
        v_dc_end=float(v),
    )
