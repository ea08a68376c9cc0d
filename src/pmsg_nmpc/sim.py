"""Multi-rate closed-loop simulator.

The plant is advanced one inner sample (T_s-i = 25 µs) at a time with the duties held;
the current controller acts every inner sample and the outer controller (NMPC or a
baseline) every ``outer.T_s`` (0.5 ms: 20 inner samples). The simulator knows the three
only through their faces:

- plant: ``advance(x, d_dq, theta, omega_r, load_current, dt) -> x`` with x = (v_dc, i_d, i_q);
- current loop: ``step(i_dq, v_dc, omega_r, i_dq_ref) -> (d_d, d_q)``, ``reset(i_dq, d_dq)``
  and ``delay`` (0 or 1: with 1, the duty computed from the samples at t_k is applied
  during [t_{k+1}, t_{k+2}), the one-sample computational delay of a real controller);
- outer controller (``pmsg_nmpc.control.outer``): ``step(v_dc, i_L, omega_r) -> (i_d_ref,
  i_q_ref, stats)``, ``reset()`` and ``T_s``; its references are used from the same
  sample on. It owns its state (the NMPC its integral e_int); the simulator owns only
  time and the plant's state.

Timing conventions: all measurements are taken at the sample instants; the speed is
sampled once per outer period and held (it is mechanical, slow); the load in force over
an interval is the one at its midpoint (so an event at t = 0.04 s acts from the sample
at 0.04 s on).

Start-up: a run starts in the closed-loop steady state of its initial load. The outer
controller is reset and first run on the reduced model (``run_reduced_loop``) for
``PREROLL_REDUCED_S`` (its slow integral state settles); the plant then starts from the
reduced loop's last bus voltage with the currents at the last references and the duty
that holds them (``steady_state_duty``), and the whole loop runs on it for
``PREROLL_FULL_S``. Both pre-rolls are discarded and the recorded run starts at t = 0.

Regulation lost: when v_dc leaves [v_min, v_max] the time is recorded; when it falls below
the floor ``V_FLOOR_FRACTION · v_min`` or rises above ``V_CEILING_FRACTION · v_max`` (or is
not finite) the run ends there cleanly, with the data up to that instant.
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

from pmsg_nmpc.control.outer import OuterController, OuterStats
from pmsg_nmpc.params import BusParams, MachineParams, ParameterError
from pmsg_nmpc.plant.bus import reduced_bus_derivative
from pmsg_nmpc.plant.loads import LoadProfile
from pmsg_nmpc.plant.machine import steady_state_duty
from pmsg_nmpc.plant.rk4 import rk4
from pmsg_nmpc.sensors import dq_to_abc

logger = logging.getLogger("pmsg_nmpc")

if TYPE_CHECKING:
    import pandas as pd

    from pmsg_nmpc.control.load_observer import LoadFeedforward, LoadObserver
    from pmsg_nmpc.control.protection import Protection, Trip
    from pmsg_nmpc.control.voltage_scale import VoltageScale
    from pmsg_nmpc.plant.switching import SwitchingRecord
    from pmsg_nmpc.sensors import Sensors

PREROLL_REDUCED_S = 0.2
PREROLL_FULL_S = 0.01
# Steady start: over the last 2 ms of the full pre-roll the mean of v_dc moves by at most
# 0.5 V from the first half to the second (noisy sensors move it by tenths of a volt).
STEADY_CHECK_S = 2e-3
STEADY_DRIFT_V = 0.5
V_FLOOR_FRACTION = 0.5
V_CEILING_FRACTION = 1.25


class Plant(Protocol):
    """A plant model advanced over one inner interval with the duties held; with
    ``gates_on=False`` every switch is off and the bridge is a diode rectifier."""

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


class RecordingPlant(Plant, Protocol):
    """A plant that can keep every switching interval of a window (the switching model)."""

    def start_recording(
        self, t_start: float, windows: Sequence[tuple[float, float]] | None = None
    ) -> None: ...

    def stop_recording(self) -> SwitchingRecord: ...


class CurrentLoop(Protocol):
    """The inner dq current controller, called every inner sample."""

    delay: int

    def reset(
        self, i_dq: tuple[float, float] = (0.0, 0.0), d_dq: tuple[float, float] = (0.0, 0.0)
    ) -> None: ...

    def step(
        self,
        i_dq: tuple[float, float],
        v_dc: float,
        omega_r: float,
        i_dq_ref: tuple[float, float],
    ) -> tuple[float, float]: ...


# Columns of the recorded trajectory, one row per inner sample (SI units): the true
# signals, then what the controllers saw (measured v_dc and dq currents, the load current
# the outer controller used: measured or estimated) and whether the gates were on.
COLUMNS = (
    "t", "v_dc", "e_int", "i_d", "i_q", "i_d_ref", "i_q_ref", "d_d", "d_q",
    "theta", "i_load", "speed_rpm", "v_dc_meas", "i_d_meas", "i_q_meas", "i_load_ctrl",
    "gates_on",
)  # fmt: skip


@dataclass(frozen=True)
class SimResult:
    """A closed-loop run.

    ``data`` has one row per inner sample and the columns ``COLUMNS``: time (s), v_dc (V),
    the outer controller's integral state e_int (V·s, NaN for a controller without one),
    currents and references (A), the duties applied over the interval that starts at the
    sample, the electrical angle (rad), the load current (A) and the speed (rpm).
    ``outer_stats`` holds the outer controller's stats of every call. ``duration`` is
    the run asked for (s); the data end earlier when the run ``ended_early``.
    ``steady_start`` tells whether the pre-rolls reached the steady state the run should
    start in (else a warning was logged; None for a run started from a pre-charged bus).
    ``trips`` lists the protection's trips. ``switching`` is the plant's record of every
    switching interval over the run (or its windows) when it was asked for, else None.
    ``record_every`` K: ``data`` keeps every K-th inner sample (1: all), ``T_record``
    = K ``T_s_inner`` apart.
    """

    data: np.ndarray
    outer_stats: tuple[OuterStats, ...]
    T_s_inner: float
    T_s_outer: float
    duration: float
    event_times: tuple[float, ...]
    regulation_lost_at: float | None
    ended_early: bool
    wall_time_s: float
    steady_start: bool | None = True
    trips: tuple[Trip, ...] = ()
    switching: SwitchingRecord | None = None
    record_every: int = 1

    @property
    def T_record(self) -> float:
        """Time (s) between the rows of ``data``."""
        return self.T_s_inner * self.record_every

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, COLUMNS.index(name)]

    def to_dataframe(self) -> pd.DataFrame:
        """The recorded run as a pandas DataFrame, one column per ``COLUMNS`` name.

        Needs pandas (``pip install "pmsg-nmpc[dataframe]"``).
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(
                'SimResult.to_dataframe needs pandas: pip install "pmsg-nmpc[dataframe]"'
            ) from None
        return pd.DataFrame(self.data, columns=list(COLUMNS))


def simulate(
    plant: Plant,
    current_loop: CurrentLoop,
    outer: OuterController,
    machine: MachineParams,
    bus: BusParams,
    speed_rpm: Callable[[float], float],
    load: LoadProfile,
    duration: float,
    T_s_inner: float = 25e-6,
    progress: Callable[[float], None] | None = None,
    record_switching: bool = False,
    *,
    sensors: Sensors | None = None,
    load_observer: LoadObserver | None = None,
    load_feedforward: LoadFeedforward | None = None,
    voltage_scale: VoltageScale | None = None,
    protection: Protection | None = None,
    start_v_dc: float | None = None,
    record_windows: Sequence[tuple[float, float]] | None = None,
    record_every: int = 1,
) -> SimResult:
    """Run the closed loop for ``duration`` (s) after the discarded pre-rolls.

    ``machine`` and ``bus`` are what the plant is (they set the pre-rolls' plant, the
    steady-state start and the bus bounds); the controllers were built from whatever
    their designer believed.

    ``speed_rpm(t)`` gives the mechanical speed (rpm); ``progress(fraction)`` is called
    now and then with the fraction of the run done. With ``record_switching`` the plant
    (then a ``RecordingPlant``) keeps every switching interval of the run, or with
    ``record_windows`` ((start, end) in s) those of the carrier periods that overlap them.

    The controllers see what ``sensors`` report (None: the true signals). Without a
    load-current sensor, ``load_observer`` estimates i_L for the outer controller from the
    measured v_dc, currents and applied duties (the estimate of the previous sample: the
    outer step comes before the duty of its own sample is known); ``load_feedforward``
    turns the change of that estimate since the last outer step into extra q current at
    every inner sample. ``voltage_scale`` (the NMPC's estimate of how much more voltage
    the machine needs than its model) is updated every sample from the measured currents
    and v_dc and the duty applied over the interval before. ``protection`` checks
    the measured phase currents and v_dc every sample; a trip turns the gates off (the
    plant's diode-rectifier mode) and holds both controllers until it restarts them.
    ``start_v_dc`` (V) starts the run from a bus pre-charged to that voltage, currents
    zero, controllers fresh, no pre-roll (instead of the steady state of the first load).
    ``record_every`` K keeps every K-th sample in ``data`` (long runs: 1/K of the memory
    and of the files; the loop itself runs every sample as always).
    """
    if not (isinstance(record_every, int) and record_every >= 1):
        raise ParameterError(f"record_every = {record_every!r}: must be a whole number ≥ 1")
    wall0 = time.perf_counter()
    ratio = round(outer.T_s / T_s_inner)
    if ratio < 1 or abs(ratio * T_s_inner - outer.T_s) > 1e-12:
        raise ValueError(f"outer period {outer.T_s} is not a multiple of {T_s_inner}")
    n_run = round(duration / T_s_inner)
    v_low, v_high = V_FLOOR_FRACTION * bus.v_min, V_CEILING_FRACTION * bus.v_max
    first_load = LoadProfile.constant(load.at(0.0))
    omega = machine.omega_r(speed_rpm(0.0))
    outer.reset()
    if start_v_dc is None:
        # Pre-roll 1: the outer controller on the reduced model, at the first load and speed.
        n_pre = round(PREROLL_FULL_S / T_s_inner / ratio) * ratio
        pre = run_reduced_loop(outer, machine, bus, speed_rpm(0.0), first_load, PREROLL_REDUCED_S)
        v_dc = pre.v_dc_end
        i_ref = (float(pre.i_d_ref[-1]), float(pre.i_q_ref[-1]))
        e_int = float(pre.stats[-1].e_int)
        d_pending = steady_state_duty(i_ref[0], i_ref[1], omega, v_dc, machine)
    else:  # a bus pre-charged through the diodes: no pre-roll, nothing flowing yet
        n_pre = 0
        v_dc, i_ref, e_int, d_pending = float(start_v_dc), (0.0, 0.0), 0.0, (0.0, 0.0)
    current_loop.reset(i_dq=i_ref, d_dq=d_pending)
    if load_observer is not None:
        # Steady start: the estimate has converged in the pre-roll; from a pre-charged bus
        # nothing is known yet.
        load_observer.reset(v_dc, first_load.at(0.0).current(v_dc) if n_pre else 0.0)
    for block in (load_feedforward, voltage_scale, protection):
        if block is not None:
            block.reset()
    x = np.array([v_dc, i_ref[0], i_ref[1]])
    rotate = sensors is not None and not sensors.params.angle.is_ideal
    d_before = d_pending  # the duty applied over the interval before the first sample

    v_pre = np.full(n_pre, np.nan)  # v_dc over the full pre-roll: did it settle?
    data = np.full((-(-n_run // record_every), len(COLUMNS)), np.nan)
    stats = []
    theta = 0.0
    lost_at = None
    ended_early = False
    gates = True
    in_band = start_v_dc is None  # has the bus been inside [v_min, v_max] yet?
    report_every = max(n_run // 100, 1)
    starts = [s for s, _ in load.segments]
    for k in range(-n_pre, n_run):
        t = k * T_s_inner
        if k % ratio == 0:  # speed is mechanical, slow: sampled once per outer period
            rpm = speed_rpm(max(t, 0.0))
            omega = machine.omega_r(rpm)
        if k < 0:
            seg = first_load.at(0.0)
        else:  # load.at(t_mid) without rebuilding its list of start times every sample
            t_mid = t + 0.5 * T_s_inner
            seg = load.segments[max(bisect.bisect_right(starts, t_mid) - 1, 0)][1]
        v_dc, i_d, i_q = float(x[0]), float(x[1]), float(x[2])
        if k < 0:
            v_pre[k + n_pre] = v_dc
        inside = bus.v_min <= v_dc <= bus.v_max
        in_band = in_band or inside  # a start-up counts from the moment the bus is up
        if k >= 0 and lost_at is None and in_band and not inside:
            lost_at = t
        i_load = seg.current(v_dc)
        # What the controllers see.
        if sensors is None:
            i_dq_m, v_m, i_load_m, omega_m, theta_m = (i_d, i_q), v_dc, i_load, omega, theta
        else:
            m = sensors.measure_dq((i_d, i_q), v_dc, i_load, theta, omega)
            i_dq_m, v_m, i_load_m, omega_m, theta_m = m.i_dq, m.v_dc, m.i_load, m.omega_r, m.theta
        if k % ratio == 0:  # the measured speed too is held per outer period
            omega_ctrl = omega_m
        if protection is not None:
            i_abc_m = dq_to_abc(i_d, i_q, theta) if sensors is None else m.i_abc
            was_on, gates = gates, protection.update(t, i_abc_m, v_m)
            if gates and not was_on:  # restart: both controllers start again from here
                outer.reset()
                for block in (load_feedforward, voltage_scale):
                    if block is not None:
                        block.reset()
                d_pending = steady_state_duty(i_dq_m[0], i_dq_m[1], omega_ctrl, v_m, machine)
                current_loop.reset(i_dq=i_dq_m, d_dq=d_pending)
        # The run ends (after the protection has seen the sample) where the bus is gone.
        if not (math.isfinite(v_dc) and v_low <= v_dc <= v_high):
            ended_early = True
            if lost_at is None:
                lost_at = max(t, 0.0)
            break
        i_ctrl = i_load_m if load_observer is None else load_observer.i_L
        if voltage_scale is not None and gates:
            voltage_scale.update(i_dq_m, v_m, d_before, omega_ctrl)
        if k % ratio == 0 and gates:
            i_d_ref, i_q_ref, st = outer.step(v_m, i_ctrl, omega_ctrl)
            i_ref = (i_d_ref, i_q_ref)
            e_int = st.e_int
            if load_feedforward is not None:
                load_feedforward.latch(i_ctrl, i_d_ref, omega_ctrl)
            if k >= 0:
                stats.append(st)
        i_ref_now = i_ref  # what the current loop is asked for this sample
        if gates:
            if load_feedforward is not None:
                i_ref_now = load_feedforward.reference(i_ref, i_ctrl, v_m)
            d_new = current_loop.step(i_dq_m, v_m, omega_ctrl, i_ref_now)
            if current_loop.delay:
                d_apply, d_pending = d_pending, d_new
            else:
                d_apply = d_new
        else:
            d_apply = d_pending = (0.0, 0.0)
        d_before = d_apply
        if load_observer is not None:
            load_observer.update(v_m, i_dq_m, d_apply)
        if k == 0 and record_switching:
            cast(RecordingPlant, plant).start_recording(0.0, record_windows)
        if k >= 0 and k % record_every == 0:
            data[k // record_every] = (
                t, v_dc, e_int, i_d, i_q, i_ref_now[0], i_ref_now[1], d_apply[0], d_apply[1],
                theta, i_load, rpm, v_m, i_dq_m[0], i_dq_m[1], i_ctrl, float(gates),
            )  # fmt: skip
        if k >= 0 and progress is not None and k % report_every == 0:
            progress(k / n_run)
        if rotate:  # the modulator turns the duty into abc at the measured angle
            d_apply = _rotate(d_apply, theta_m - theta)
        x = plant.advance(x, d_apply, theta, omega, seg.current, T_s_inner, gates_on=gates)
        theta = (theta + omega * T_s_inner) % (2.0 * math.pi)
    if progress is not None:
        progress(1.0)
    started = record_switching and len(stats) > 0
    record = cast(RecordingPlant, plant).stop_recording() if started else None
    kept = data[: int(np.sum(np.isfinite(data[:, 0])))]
    steady = (
        None if start_v_dc is not None else _settled(v_pre, bus, round(STEADY_CHECK_S / T_s_inner))
    )
    if steady is False and len(kept):
        logger.warning(
            "the run does not start in steady state: v_dc = %.1f V at t = 0 (v_ref = %g V); "
            "the pre-roll (%g s reduced, %g s full loop) is too short for this bus",
            kept[0, 1],
            bus.v_ref,
            PREROLL_REDUCED_S,
            PREROLL_FULL_S,
        )
    return SimResult(
        data=kept,
        outer_stats=tuple(stats),
        T_s_inner=T_s_inner,
        T_s_outer=outer.T_s,
        duration=duration,
        event_times=tuple(t for t in load.event_times if t < duration),
        regulation_lost_at=lost_at,
        ended_early=ended_early,
        wall_time_s=time.perf_counter() - wall0,
        steady_start=steady,
        trips=tuple(protection.trips) if protection is not None else (),
        switching=record,
        record_every=record_every,
    )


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
    (V, default v_ref).
    """
    T_s = controller.T_s
    omega_r = machine.omega_r(speed_rpm)
    n = int(round(duration / T_s))
    v = bus.v_ref if v_dc0 is None else v_dc0
    rows = np.zeros((n, 5))
    stats = []
    for k in range(n):
        t = k * T_s
        seg = load.at(t)
        i_load = seg.current(v)
        i_d, i_q, st = controller.step(v, i_load, omega_r)
        rows[k] = (t, v, i_d, i_q, i_load)
        stats.append(st)

        def f(x, i_d=i_d, i_q=i_q, seg=seg):
            return reduced_bus_derivative(x, i_d, i_q, omega_r, seg.current(x), machine, bus)

        v = rk4(f, v, T_s, substeps)
    return ReducedLoopResult(
        t=rows[:, 0].copy(),
        v_dc=rows[:, 1].copy(),
        i_d_ref=rows[:, 2].copy(),
        i_q_ref=rows[:, 3].copy(),
        i_load=rows[:, 4].copy(),
        stats=tuple(stats),
        v_dc_end=float(v),
    )
