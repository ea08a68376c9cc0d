"""Multi-rate closed-loop simulator.

The plant is advanced one inner sample (T_s-i = 25 µs) at a time with the duties held;
the current controller acts every inner sample and the outer controller (NMPC or a
baseline) every ``outer.T_s`` (0.5 ms: 20 inner samples). The simulator knows the three
only through their faces:

- plant: ``advance(x, d_dq, theta, omega_r, load_current, dt) -> x`` with x = (v_dc, i_d, i_q);
- current loop: ``step(i_dq, v_dc, omega_r, i_dq_ref) -> (d_d, d_q)`` and ``delay`` (0 or 1:
  with 1, the duty computed from the samples at t_k is applied during [t_{k+1}, t_{k+2}),
  the one-sample computational delay of a real controller);
- outer loop: ``step(v_dc, e_int, i_L, omega_r) -> (i_d_ref, i_q_ref, stats)`` and ``T_s``;
  its references are used from the same sample on. e_int is integrated here by forward
  Euler, e_int += T_s (v_ref - v_dc), as in the NMPC's model.

Timing conventions: all measurements are taken at the sample instants; the speed is
sampled once per outer period and held (it is mechanical, slow); the load in force over
an interval is the one at its midpoint (so an event at t = 0.04 s acts from the sample
at 0.04 s on).

Start-up: a run starts in the closed-loop steady state of its initial load. The outer
controller is first run on the reduced model for ``PREROLL_REDUCED_S`` (its slow
integral state settles), then the whole loop on the real plant for ``PREROLL_FULL_S``;
both pre-rolls are discarded and the recorded run starts at t = 0.

Regulation lost: when v_dc leaves [v_min, v_max] the time is recorded; when it falls below
the floor ``V_FLOOR_FRACTION · v_min`` or rises above ``V_CEILING_FRACTION · v_max`` (or is
not finite) the run ends there cleanly, with the data up to that instant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.loads import LoadProfile
from pmsg_nmpc.plant.machine import steady_state_voltage
from pmsg_nmpc.plant.reduced import run_reduced_loop

PREROLL_REDUCED_S = 0.2
PREROLL_FULL_S = 0.01
V_FLOOR_FRACTION = 0.5
V_CEILING_FRACTION = 1.25


class Plant(Protocol):
    def advance(self, x, d_dq, theta, omega_r, load_current, dt) -> np.ndarray: ...


class CurrentLoop(Protocol):
    delay: int

    def step(self, i_dq, v_dc, omega_r, i_dq_ref) -> tuple[float, float]: ...


class OuterLoop(Protocol):
    T_s: float

    def step(self, v_dc, e_int, i_L, omega_r) -> tuple[float, float, object]: ...


# Columns of the recorded trajectory, one row per inner sample (SI units).
COLUMNS = (
    "t", "v_dc", "e_int", "i_d", "i_q", "i_d_ref", "i_q_ref", "d_d", "d_q",
    "theta", "i_load", "speed_rpm",
)  # fmt: skip


@dataclass(frozen=True)
class SimResult:
    """A closed-loop run.

    ``data`` has one row per inner sample and the columns ``COLUMNS``: time (s), v_dc (V),
    e_int (V·s), currents and references (A), the duties applied over the interval that
    starts at the sample, the electrical angle (rad), the load current (A) and the speed
    (rpm). ``outer_stats`` holds the outer controller's stats of every call.
    ``switching`` is the plant's record of every switching interval over the run, for a
    plant that keeps one (``start_recording``/``stop_recording``), else None.
    """

    data: np.ndarray
    outer_stats: tuple
    T_s_inner: float
    T_s_outer: float
    event_times: tuple[float, ...]
    regulation_lost_at: float | None
    ended_early: bool
    wall_time_s: float
    switching: object | None = None

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, COLUMNS.index(name)]


def simulate(
    plant: Plant,
    current_loop: CurrentLoop,
    outer: OuterLoop,
    machine: MachineParams,
    bus: BusParams,
    speed_rpm: Callable[[float], float],
    load: LoadProfile,
    duration: float,
    T_s_inner: float = 25e-6,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the closed loop for ``duration`` (s) after the discarded pre-rolls.

    ``speed_rpm(t)`` gives the mechanical speed (rpm); ``progress(fraction)`` is called
    now and then with the fraction of the run done.
    """
    wall0 = time.perf_counter()
    ratio = round(outer.T_s / T_s_inner)
    if ratio < 1 or abs(ratio * T_s_inner - outer.T_s) > 1e-12:
        raise ValueError(f"outer period {outer.T_s} is not a multiple of {T_s_inner}")
    n_pre = round(PREROLL_FULL_S / T_s_inner / ratio) * ratio
    n_run = round(duration / T_s_inner)
    v_low, v_high = V_FLOOR_FRACTION * bus.v_min, V_CEILING_FRACTION * bus.v_max

    # Pre-roll 1: the outer loop on the reduced model, at the initial load and speed.
    first_load = LoadProfile.constant(load.at(0.0))
    pre = run_reduced_loop(
        outer, machine, bus, speed_rpm(0.0), first_load, PREROLL_REDUCED_S, outer.T_s
    )
    v_dc, e_int = float(pre.v_dc[-1]), float(pre.e_int[-1])
    i_ref = (float(pre.i_d_ref[-1]), float(pre.i_q_ref[-1]))
    omega = machine.omega_r(speed_rpm(0.0))
    v_d, v_q = steady_state_voltage(i_ref[0], i_ref[1], omega, machine)
    d_pending = (2.0 * v_d / v_dc, 2.0 * v_q / v_dc)
    if hasattr(current_loop, "reset"):
        current_loop.reset(i_dq=i_ref, d_dq=d_pending)
    x = np.array([v_dc, i_ref[0], i_ref[1]])

    data = np.full((n_run, len(COLUMNS)), np.nan)
    stats = []
    theta = 0.0
    lost_at = None
    ended_early = False
    delay = int(getattr(current_loop, "delay", 0))
    report_every = max(n_run // 100, 1)
    for k in range(-n_pre, n_run):
        t = k * T_s_inner
        if k % ratio == 0:  # speed is mechanical, slow: sampled once per outer period
            rpm = speed_rpm(max(t, 0.0))
            omega = machine.omega_r(rpm)
        seg = load.at(max(t + 0.5 * T_s_inner, 0.0)) if k >= 0 else first_load.at(0.0)
        v_dc = float(x[0])
        if not (math.isfinite(v_dc) and v_low <= v_dc <= v_high):
            ended_early = True
            if lost_at is None:
                lost_at = max(t, 0.0)
            break
        if k >= 0 and lost_at is None and not bus.v_min <= v_dc <= bus.v_max:
            lost_at = t
        i_load = seg.current(v_dc)
        if k % ratio == 0:
            i_d_ref, i_q_ref, st = outer.step(v_dc, e_int, i_load, omega)
            i_ref = (i_d_ref, i_q_ref)
            if k >= 0:
                stats.append(st)
            e_int += outer.T_s * (bus.v_ref - v_dc)
        d_new = current_loop.step((float(x[1]), float(x[2])), v_dc, omega, i_ref)
        if delay:
            d_apply, d_pending = d_pending, d_new
        else:
            d_apply = d_new
        if k == 0 and hasattr(plant, "start_recording"):
            plant.start_recording(0.0)
        if k >= 0:
            data[k] = (
                t, v_dc, e_int, x[1], x[2], i_ref[0], i_ref[1], d_apply[0], d_apply[1],
                theta, i_load, rpm,
            )  # fmt: skip
            if progress is not None and k % report_every == 0:
                progress(k / n_run)
        x = plant.advance(x, d_apply, theta, omega, seg.current, T_s_inner)
        theta = (theta + omega * T_s_inner) % (2.0 * math.pi)
    if progress is not None:
        progress(1.0)
    record = plant.stop_recording() if getattr(plant, "recording", False) else None
    kept = data[: int(np.sum(np.isfinite(data[:, 0])))]
    return SimResult(
        data=kept,
        outer_stats=tuple(stats),
        T_s_inner=T_s_inner,
        T_s_outer=outer.T_s,
        event_times=tuple(t for t in load.event_times if t < duration),
        regulation_lost_at=lost_at,
        ended_early=ended_early,
        wall_time_s=time.perf_counter() - wall0,
        switching=record,
    )
