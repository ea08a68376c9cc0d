"""Figures (PNG through matplotlib's Agg renderer: no display, no pyplot).

Every figure has a fixed layout (margins in inches, ``_figure``): a layout engine
(constrained layout) measured half of the drawing time, ≈ 0.2 s per figure. Labels are
plain text (i_d, v_dc): the first mathtext label of a process costs ≈ 0.15 s. Import
this module only where a figure is drawn (matplotlib costs ≈ 0.3 s to import).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from pmsg_nmpc.compare import Comparison
    from pmsg_nmpc.operating_map import MapPoint
    from pmsg_nmpc.sim import SimResult


def _figure(width: float, height: float, *, titles: int = 1, right: float = 0.25) -> Figure:
    """A figure of width × height inches with fixed margins: 0.85 in on the left (tick
    labels and the axis label), ``right`` in on the right (a twin axis or a colorbar
    needs more), 0.55 in at the bottom and 0.3 in plus 0.3 in per title line on top."""
    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(
        left=0.85 / width,
        right=1.0 - right / width,
        bottom=0.55 / height,
        top=1.0 - (0.3 + 0.3 * titles) / height,
        hspace=0.12,
    )
    return fig


def _save(fig: Figure, path: Path) -> None:
    """The figure as a PNG at 100 dpi (an 8 × 6 in figure is 800 × 600 pixels, the text
    at 8–12 pt still 11–17 pixels high): 120 dpi has 44 % more pixels to rasterise and
    encode, ≈ 0.015 s of CPU per figure (measured), and `simulate` draws three. zlib
    level 1 rather than PIL's default 6: the same pixels (PNG is lossless) in ≈ 25 %
    more bytes, and the densest figure (the phase currents) encodes in 0.11 s instead of
    0.17 s."""
    fig.savefig(path, dpi=100, pil_kwargs={"compress_level": 1})


def plot_operating_map(
    points: list[MapPoint], limit_speeds: np.ndarray, limit_kw: np.ndarray, path: Path, title: str
) -> None:
    """Contours of the optimal |i| over speed × power, binding regions and infeasible area.

    The infeasible area is drawn above the largest deliverable power (limit_kw at
    limit_speeds), the exact edge, rather than from the coarse grid.
    """
    speeds = np.unique([p.speed_rpm for p in points])
    powers = np.unique([p.power_kw for p in points])
    index = {(p.speed_rpm, p.power_kw): p for p in points}
    i_abs = np.array([[index[(s, w)].i_abs_A for s in speeds] for w in powers])
    code = {"none": 0, "current": 1, "voltage": 2, "infeasible": 3}
    region = np.array([[code[index[(s, w)].binding] for s in speeds] for w in powers])

    fig = _figure(7.5, 5.0)
    ax = fig.subplots()
    cs = ax.contourf(speeds, powers, i_abs, levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="optimal |i| (A, peak)")
    for value, hatch, label in ((1, "//", "current limit binds"), (2, "..", "voltage limit binds")):
        mask = np.where(region == value, 1.0, np.nan)
        if np.isfinite(mask).any():
            ax.contourf(speeds, powers, mask, levels=[0.5, 1.5], colors="none", hatches=[hatch])
            ax.plot([], [], " ", label=f"{hatch}  {label}")
    top = max(powers.max(), limit_kw.max())
    ax.fill_between(
        limit_speeds, np.minimum(limit_kw, top), top, color="0.75", zorder=3, label="infeasible"
    )
    ax.plot(limit_speeds, limit_kw, "k-", lw=1.2, zorder=4, label="largest deliverable power")
    ax.set_ylim(powers.min(), powers.max())
    ax.set_xlabel("speed (rpm)")
    ax.set_ylabel("power delivered to the bus (kW)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    _save(fig, path)


def plot_dq_and_bus(result, bus, path: Path, title: str) -> None:
    """Fig. 4a/5a: dq currents with their references (top), v_dc with its bounds (bottom)."""
    t_ms = 1e3 * result["t"]
    fig = _figure(8, 6)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(t_ms, result["i_d"], color="C0", lw=1.2, label="i_d")
    top.plot(t_ms, result["i_d_ref"], "--", color="C0", lw=1.0, label="i_d*")
    top.plot(t_ms, result["i_q"], color="C1", lw=1.2, label="i_q")
    top.plot(t_ms, result["i_q_ref"], "--", color="C1", lw=1.0, label="i_q*")
    top.set_ylabel("dq currents (A)")
    top.legend(ncol=4, fontsize=8, loc="best")
    top.grid(alpha=0.3)
    bottom.plot(t_ms, result["v_dc"], color="k", lw=1.2, label="v_dc")
    bottom.axhline(bus.v_ref, ls="--", color="C2", lw=1.0, label="v*")
    bottom.axhline(bus.v_min, ls="--", color="C3", lw=1.0, label="bounds")
    bottom.axhline(bus.v_max, ls="--", color="C3", lw=1.0)
    bottom.fill_between(
        t_ms, 0.99 * bus.v_ref, 1.01 * bus.v_ref, color="C2", alpha=0.15, label="±1 %"
    )
    _mark_trips(bottom, result)
    bottom.set_ylabel("bus voltage (V)")
    bottom.set_xlabel("time (ms)")
    bottom.legend(ncol=4, fontsize=8, loc="best")
    bottom.grid(alpha=0.3)
    fig.suptitle(title)
    _save(fig, path)


def plot_phase(t, i_abc, d_abc, path: Path, title: str) -> None:
    """Fig. 4b/5b: phase currents (top) and abc modulation indices (bottom)."""
    t_ms = 1e3 * np.asarray(t)
    fig = _figure(8, 6)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for k, name in enumerate("abc"):
        top.plot(t_ms, i_abc[:, k], lw=0.8, label=f"i_{name}")
        bottom.plot(t_ms, d_abc[:, k], lw=0.8, label=f"d_{name}")
    top.set_ylabel("phase currents (A)")
    bottom.axhline(1.0, ls="--", color="C3", lw=0.8)
    bottom.axhline(-1.0, ls="--", color="C3", lw=0.8)
    bottom.set_ylabel("modulation index (-)")
    bottom.set_xlabel("time (ms)")
    for ax in (top, bottom):
        ax.legend(ncol=3, fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    _save(fig, path)


def plot_pwm_phase_currents(result, waveform: dict, path: Path, title: str) -> None:
    """Phase currents with their PWM ripple (every switching interval) over a window,
    beside the sampled (ripple-free) currents of the controller."""
    from pmsg_nmpc.metrics import phase_quantities

    t_w = 1e3 * waveform["t_s"]
    i_abc, _ = phase_quantities(result)
    t = 1e3 * result["t"]
    inside = (t >= t_w[0]) & (t <= t_w[-1])
    fig = _figure(8, 4)
    ax = fig.subplots()
    for k, name in enumerate("abc"):
        ax.plot(t_w, waveform[f"i_{name}_A"], lw=0.7, color=f"C{k}", label=f"i_{name} (PWM)")
        ax.plot(
            t[inside], i_abc[inside, k], ".", ms=2.5, color="k", label="samples" if k == 0 else None
        )
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("phase currents (A)")
    ax.legend(ncol=4, fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    ax.set_title(title)
    _save(fig, path)


def _compared_runs(comparison: Comparison) -> dict[str, SimResult]:
    return {k: r for k, r in comparison.results.items() if r is not None and len(r["t"])}


def _comparison_title(comparison: Comparison) -> str:
    return f"{comparison.scenario} ({comparison.model} model)"


def plot_comparison_v_dc(comparison: Comparison, path: Path) -> None:
    """v_dc of every compared controller overlaid, with the load events and the instant
    each lost regulation."""
    fig = _figure(8, 4)
    ax = fig.subplots()
    for k, (name, r) in enumerate(_compared_runs(comparison).items()):
        ax.plot(r["t"] * 1e3, r["v_dc"], color=f"C{k}", lw=1.0, label=name)
        if r.regulation_lost_at is not None:
            ax.axvline(r.regulation_lost_at * 1e3, color=f"C{k}", ls=":", lw=0.8)
    for t in comparison.event_times_s:
        ax.axvline(t * 1e3, ls="--", lw=0.6, color="0.6")
    ax.set_xlabel("t (ms)")
    ax.set_ylabel("v_dc (V)")
    ax.set_title(
        f"{_comparison_title(comparison)}: bus voltage (dashed: load events; dotted: "
        "regulation lost)"
    )
    ax.legend(fontsize=8)
    _save(fig, path)


def plot_comparison_currents(comparison: Comparison, path: Path) -> None:
    """dq currents (solid) and references (dashed) of every compared controller."""
    fig = _figure(8, 6)
    ax_d, ax_q = fig.subplots(2, 1, sharex=True)
    for k, (name, r) in enumerate(_compared_runs(comparison).items()):
        color = f"C{k}"
        ax_d.plot(r["t"] * 1e3, r["i_d"], color=color, lw=1.0, label=name)
        ax_d.plot(r["t"] * 1e3, r["i_d_ref"], color=color, lw=0.8, ls="--")
        ax_q.plot(r["t"] * 1e3, r["i_q"], color=color, lw=1.0, label=name)
        ax_q.plot(r["t"] * 1e3, r["i_q_ref"], color=color, lw=0.8, ls="--")
    ax_d.set_ylabel("i_d (A)")
    ax_q.set_ylabel("i_q (A)")
    ax_q.set_xlabel("t (ms)")
    ax_d.set_title(f"{_comparison_title(comparison)}: dq currents (solid) and references (dashed)")
    ax_d.legend(fontsize=8)
    _save(fig, path)


def plot_comparison_limits(comparison: Comparison, machine, bus, path: Path) -> None:
    """What every compared controller does with its limits: left, the measured dq
    currents in the plane with the current circle and the voltage ellipse at v_ref and
    the highest speed of the run (the tightest ellipse the bus reference allows); right,
    over time, the share of the circle |i_dq| / I_peak, the share of the voltage
    ω_r √((L_q i_q)² + (L_d i_d + λ_m)²) / (v_dc/2) (the paper's ellipse: 1 is its edge)
    and v_dc with its bounds."""
    runs = _compared_runs(comparison)
    fig = _figure(12.0, 6.5)
    fig.subplots_adjust(wspace=0.25, hspace=0.15)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.3))
    plane = fig.add_subplot(grid[:, 0])
    circle_ax = fig.add_subplot(grid[0, 1])
    ellipse_ax = fig.add_subplot(grid[1, 1], sharex=circle_ax)
    bus_ax = fig.add_subplot(grid[2, 1], sharex=circle_ax)
    m = machine
    angle = np.linspace(0.0, 2.0 * np.pi, 721)
    plane.plot(m.i_peak * np.cos(angle), m.i_peak * np.sin(angle), "k-", lw=1.0, label="I_peak")
    speeds = [float(np.max(r["speed_rpm"])) for r in runs.values()]
    if speeds:
        w = m.omega_r(max(speeds))
        reach = 0.5 * bus.v_ref / w
        plane.plot(
            (reach * np.cos(angle) - m.lambda_m) / m.L_d,
            reach * np.sin(angle) / m.L_q,
            "k--",
            lw=1.0,
            label=f"ellipse, {bus.v_ref:g} V, {max(speeds):g} rpm",
        )
    for k, (name, r) in enumerate(runs.items()):
        color = f"C{k}"
        t_ms = 1e3 * r["t"]
        i_d, i_q = r["i_d"], r["i_q"]
        w_t = m.omega_r(r["speed_rpm"])
        v_use = w_t * np.hypot(m.L_q * i_q, m.L_d * i_d + m.lambda_m) / (0.5 * r["v_dc"])
        plane.plot(i_d, i_q, color=color, lw=0.9, label=name)
        circle_ax.plot(t_ms, np.hypot(i_d, i_q) / m.i_peak, color=color, lw=0.9, label=name)
        ellipse_ax.plot(t_ms, v_use, color=color, lw=0.9)
        bus_ax.plot(t_ms, r["v_dc"], color=color, lw=0.9)
    plane.set_xlim(-1.1 * m.i_peak, 0.3 * m.i_peak)
    plane.set_ylim(-1.1 * m.i_peak, 0.3 * m.i_peak)
    plane.set_aspect("equal")
    plane.set_xlabel("i_d (A)")
    plane.set_ylabel("i_q (A)")
    plane.legend(fontsize=7, loc="upper left")
    for ax, label in ((circle_ax, "|i| / I_peak"), (ellipse_ax, "|v| / (v_dc/2)")):
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_ylabel(label)
    for level in (bus.v_min, bus.v_max):
        bus_ax.axhline(level, color="C3", ls="--", lw=0.8)
    bus_ax.set_ylabel("v_dc (V)")
    bus_ax.set_xlabel("t (ms)")
    circle_ax.legend(fontsize=7)
    for ax in (plane, circle_ax, ellipse_ax, bus_ax):
        ax.grid(alpha=0.3)
    fig.suptitle(f"{_comparison_title(comparison)}: current circle, voltage ellipse, bus bounds")
    _save(fig, path)


def _mark_trips(ax, result: SimResult) -> None:
    for k, trip in enumerate(result.trips):
        label = "trip" if k == 0 else None
        ax.axvline(1e3 * trip.t_s, color="C3", ls=":", lw=1.0, label=label)
        if trip.restarted_s is not None:
            ax.axvline(1e3 * trip.restarted_s, color="C2", ls=":", lw=1.0)


def plot_power_torque_speed(result: SimResult, machine, path: Path, title: str) -> None:
    """Air-gap power and torque (generating: negative), |i_dq| against I_peak, and the
    speed when it varies; the protection's trips (dotted red) and restarts (dotted green)."""
    from pmsg_nmpc.plant.machine import electrical_power, torque

    t_ms = 1e3 * result["t"]
    i_d, i_q = result["i_d"], result["i_q"]
    omega_r = machine.omega_r(result["speed_rpm"])
    speed_varies = len(t_ms) > 0 and np.ptp(result["speed_rpm"]) > 0.0
    rows = 3 if speed_varies else 2
    fig = _figure(8, 2.4 * rows + 1, right=0.85)
    axes = fig.subplots(rows, 1, sharex=True)
    power_ax, current_ax = axes[0], axes[1]
    power_ax.plot(t_ms, 1e-3 * electrical_power(i_d, i_q, omega_r, machine), color="C0")
    power_ax.set_ylabel("P_e (kW)", color="C0")
    torque_ax = power_ax.twinx()
    torque_ax.plot(t_ms, torque(i_d, i_q, machine), color="C1", lw=0.8)
    torque_ax.set_ylabel("T_e (N·m)", color="C1")
    current_ax.plot(t_ms, np.hypot(i_d, i_q), color="k", lw=1.0, label="|i_dq|")
    current_ax.axhline(machine.i_peak, ls="--", color="C3", lw=1.0, label="I_peak")
    current_ax.set_ylabel("current (A)")
    if speed_varies:
        axes[2].plot(t_ms, result["speed_rpm"], color="C4")
        axes[2].set_ylabel("speed (rpm)")
    for ax in axes:
        _mark_trips(ax, result)
        ax.grid(alpha=0.3)
    current_ax.legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("time (ms)")
    fig.suptitle(title)
    _save(fig, path)
