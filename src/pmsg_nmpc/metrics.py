"""Metrics of a closed-loop run (what ``metrics.json`` holds)."""

from __future__ import annotations

import math

import numpy as np

from pmsg_nmpc.frames import dq0_to_abc
from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.machine import copper_loss
from pmsg_nmpc.sim import SimResult

SETTLING_BAND = 0.01  # ±1 % of v_ref, the paper's "regulated within 10 ms"
RIPPLE_WINDOW_S = 5e-3  # ripple and THD over the last 5 ms of a level: its steady state


def phase_quantities(result: SimResult) -> tuple[np.ndarray, np.ndarray]:
    """Phase currents (A, peak-valued) and abc modulation indices, K⁻¹(·, ·, 0)."""
    theta = result["theta"]
    zeros = np.zeros_like(theta)
    i_abc = dq0_to_abc(np.stack([result["i_d"], result["i_q"], zeros], axis=-1), theta)
    d_abc = dq0_to_abc(np.stack([result["d_d"], result["d_q"], zeros], axis=-1), theta)
    return i_abc, d_abc


def settling_time(t: np.ndarray, v: np.ndarray, t_event: float, v_ref: float) -> float:
    """Time (s) after t_event from which v stays within ±1 % of v_ref (NaN if never)."""
    outside = np.flatnonzero(np.abs(v - v_ref) > SETTLING_BAND * v_ref)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == len(t) - 1:
        return math.nan
    return max(float(t[last + 1]) - t_event, 0.0)


def level_windows(result: SimResult) -> list[tuple[float, float]]:
    """(start, end) of each load level; a run that ended early leaves later ones empty."""
    t = result["t"]
    edges = [0.0, *result.event_times, max((float(t[-1]) + result.T_s_inner, *result.event_times))]
    return list(zip(edges[:-1], edges[1:], strict=True))


def switching_metrics(record, start: float, end: float, machine: MachineParams) -> dict:
    """PWM ripple (peak-to-peak of i_d, i_q per carrier period, mean) and phase-current
    THD over the last ``RIPPLE_WINDOW_S`` of [start, end), from the switching record."""
    from pmsg_nmpc.plant.switching import current_ripple_pp, phase_current_thd

    lo = max(start, end - RIPPLE_WINDOW_S)
    rip = record.ripple
    per = (rip.t >= lo) & (rip.t < end)
    wf = record.waveform
    win = (wf.t >= lo) & (wf.t < end)
    d_pp, q_pp = current_ripple_pp(rip.i_d_pp[per], rip.i_q_pp[per])
    f_e = float(np.mean(np.gradient(np.unwrap(wf.theta[win]), wf.t[win]))) / (2 * math.pi)
    thd = phase_current_thd(wf.t[win], wf.i_a[win], f_e)
    return {"i_ripple_pp_A": {"d": d_pp, "q": q_pp}, "i_thd_pct": 100.0 * thd}


def compute_metrics(result: SimResult, machine: MachineParams, bus: BusParams) -> dict:
    """The run's metrics (SI units; names carry the unit)."""
    t, v = result["t"], result["v_dc"]
    i_d, i_q = result["i_d"], result["i_q"]
    d_abs = np.hypot(result["d_d"], result["d_q"])
    i_abc, _ = phase_quantities(result)
    events = []
    for (start, end), t_e in zip(level_windows(result)[1:], result.event_times, strict=False):
        window = (t >= start) & (t < end)
        if not window.any():  # the run ended (regulation lost) before this event
            continue
        dev = v[window] - bus.v_ref
        extreme = float(v[window][np.argmax(np.abs(dev))])
        ts = settling_time(t[window], v[window], t_e, bus.v_ref)
        events.append({"t_s": t_e, "v_dc_extreme_V": extreme, "settling_time_ms": 1e3 * ts})
    levels = []
    for start, end in level_windows(result):
        inside = np.flatnonzero((t >= start) & (t < end))
        if inside.size == 0:  # not reached
            continue
        last = inside[-1]
        levels.append(
            {
                "t_start_s": start,
                "t_end_s": float(t[last]),
                "i_d_end_A": float(i_d[last]),
                "i_q_end_A": float(i_q[last]),
                "i_abs_end_A": float(math.hypot(i_d[last], i_q[last])),
                "v_dc_end_V": float(v[last]),
                "d_abs_max": float(d_abs[(t >= start) & (t < end)].max()),
            }
        )
        if result.switching is not None:
            levels[-1] |= switching_metrics(result.switching, start, end, machine)
    solve_us = np.array([s.solve_time_us for s in result.outer_stats], dtype=float)
    extra = {}
    if result.switching is not None:  # the last level's steady state
        extra = {k: levels[-1][k] for k in ("i_ripple_pp_A", "i_thd_pct")}
    return extra | {
        "v_dc_min_V": float(v.min()),
        "v_dc_max_V": float(v.max()),
        "events": events,
        "levels": levels,
        "i_d_final_A": float(i_d[-1]),
        "i_q_final_A": float(i_q[-1]),
        "d_abs_max": float(d_abs.max()),
        "i_abs_max_A": float(np.hypot(i_d, i_q).max()),
        "i_rms_A": float(np.sqrt(np.mean(i_abc**2))),
        "copper_loss_J": float(np.sum(copper_loss(i_d, i_q, machine)) * result.T_s_inner),
        "nmpc_solve_us": {
            "median": float(np.median(solve_us)),
            "p99": float(np.percentile(solve_us, 99)),
            "max": float(solve_us.max()),
        },
        "nmpc_fallbacks": int(sum(bool(getattr(s, "fallback", False)) for s in result.outer_stats)),
        "regulation_lost": result.regulation_lost_at is not None,
        "regulation_lost_at_s": result.regulation_lost_at,
        "ended_early": result.ended_early,
        "simulated_s": float(t[-1] + result.T_s_inner),
        "wall_time_s": result.wall_time_s,
    }
