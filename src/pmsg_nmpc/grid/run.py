"""The command line's grid runs: ``simulate`` and ``compare`` on a ``[[unit]]`` scenario,
their result folders (timeseries.csv, metrics.json, the figures) and printed tables."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from pmsg_nmpc.control.outer import REGISTRY
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.grid.metrics import (
    battery_power,
    grid_checks,
    grid_metrics,
    levels,
    node_voltages,
    output_power,
    settling,
)
from pmsg_nmpc.grid.model import Grid, is_grid_source, load_grid
from pmsg_nmpc.grid.simulate import GridResult, simulate_grid
from pmsg_nmpc.io.result_files import json_writer, write_atomically, write_csv
from pmsg_nmpc.sim.metrics import SETTLING_BAND
from pmsg_nmpc.sim.requirements import verdict

__all__ = ["is_grid_source", "simulate_command", "compare_command", "VARIANTS"]

# compare on a grid: (label, sharing, outer controller of every generator)
VARIANTS = (
    ("droop-PI", "droop", "pi-mtpa"),
    ("droop-NMPC", "droop", "nmpc"),
    ("coordinated-NMPC", "coordinated", "nmpc"),
)


def timeseries(result: GridResult) -> dict[str, np.ndarray]:
    """The columns of a grid run's timeseries.csv (SI units in the names)."""
    grid, net = result.grid, result.network
    cols: dict[str, np.ndarray] = {"t_s": result.t}
    v = node_voltages(result)
    for n, name in enumerate(grid.node_names):
        cols[f"v_{name}_V"] = v[:, n]
    p = output_power(result)
    for g, gen in enumerate(grid.generators):
        cols[f"p_{gen.name}_W"] = p[:, g]
        unit = result.units[g]
        m = len(unit.data)
        for key, col in (("i_d", "i_d"), ("i_q", "i_q"), ("speed_rpm", "speed_rpm")):
            values = np.full(len(result.t), np.nan)
            values[:m] = unit[col][: len(result.t)]
            cols[f"{key}_{gen.name}" + ("" if key == "speed_rpm" else "_A")] = values
    for c, cable in enumerate(grid.cables):
        cols[f"i_{cable.name}_A"] = result.x[:, net.sl["i_c"]][:, c]
    pb = battery_power(result)
    for b, bat in enumerate(grid.batteries):
        cols[f"p_{bat.name}_W"] = pb[:, b]
        cols[f"i_{bat.name}_A"] = result.x[:, net.sl["i_o"]][:, b]
        cols[f"soc_{bat.name}"] = result.x[:, net.sl["soc"]][:, b]
    cols["restoration_V"] = result.delta
    return cols


def figure_writers(results: dict[str, GridResult], prefix: str) -> dict[str, Callable]:
    """``<prefix>_voltages.png`` (every node's voltage; with several runs the pilot
    node's of each) and ``<prefix>_power.png`` (each unit's power)."""

    def voltages(path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for label, r in results.items():
            v = node_voltages(r)
            names = r.grid.node_names
            if len(results) == 1:
                for n, name in enumerate(names):
                    ax.plot(1e3 * r.t, v[:, n], label=name, lw=1)
            else:
                ax.plot(1e3 * r.t, v[:, names.index(r.grid.pilot)], label=label, lw=1)
        grid = next(iter(results.values())).grid
        for t in grid.event_times:
            ax.axvline(1e3 * t, color="0.7", lw=0.8, ls=":")
        ax.axhline(grid.params.v_ref, color="0.5", lw=0.6)
        ax.set_xlabel("t (ms)")
        ax.set_ylabel("node voltage (V)" if len(results) == 1 else f"v_{grid.pilot} (V)")
        ax.set_title(f"{grid.name}: " + ("node voltages" if len(results) == 1 else "pilot node"))
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    def power(path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(len(results), 1, figsize=(8, 2.6 * len(results)), squeeze=False)
        for ax, (label, r) in zip(axes[:, 0], results.items(), strict=True):
            p, pb = output_power(r), battery_power(r)
            for g, gen in enumerate(r.grid.generators):
                ax.plot(1e3 * r.t, p[:, g] / 1e3, label=gen.name, lw=1)
            for b, bat in enumerate(r.grid.batteries):
                ax.plot(1e3 * r.t, pb[:, b] / 1e3, label=bat.name, lw=1, ls="--")
            ax.set_ylabel("power (kW)")
            ax.set_title(label, fontsize=9)
            ax.legend(fontsize=8)
        axes[-1, 0].set_xlabel("t (ms)")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    return {f"{prefix}_voltages.png": voltages, f"{prefix}_power.png": power}


def run_grid(grid: Grid, record_every: int = 1) -> tuple[GridResult, dict]:
    """Run the grid; its metrics with the verdict."""
    result = simulate_grid(grid, record_every=record_every)
    metrics = grid_metrics(result)
    metrics["verdict"] = verdict(grid_checks(result, metrics))
    return result, metrics


def simulate_command(
    source: str,
    out: Path,
    default_out: bool,
    duration: float | None = None,
    plots: bool = True,
    record_every: int = 1,
    echo: Callable[[str], None] = print,
    model: str | None = None,
) -> list[str]:
    """``pmsg-nmpc simulate`` on a grid scenario: the result folder (``out``, or
    ``out/<name>`` when ``default_out``) and a summary; the failed requirements."""
    grid = load_grid(source).with_options(duration=duration).with_model(model)
    if record_every < 1:
        raise ParameterError(f"--record-every {record_every}: must be a whole number ≥ 1")
    out_dir = out / grid.name if default_out else out
    result, metrics = run_grid(grid, record_every)
    writers = {"timeseries.csv": lambda p: write_csv(p, timeseries(result))}
    writers["metrics.json"] = json_writer(metrics)
    if plots:
        writers.update(figure_writers({grid.name: result}, "grid"))
    write_atomically(out_dir, writers, kind="simulate", run={"grid": grid.name})
    for line in summary(metrics):
        echo(line)
    echo(f"wrote {out_dir}")
    return [f"{c['name']}: {c['detail']}" for c in metrics["verdict"]["checks"] if not c["passed"]]


def summary(metrics: dict) -> list[str]:
    lines = []
    for name, node in metrics["nodes"].items():
        lo, hi = node["v_min_V"], node["v_max_V"]
        lines.append(f"node {name:12s} v {lo:7.1f} .. {hi:7.1f} V" if lo is not None else name)
    for name, unit in metrics["units"].items():
        powers = ", ".join(
            "-" if lv["power_kW"] is None else f"{lv['power_kW']:.1f}" for lv in unit["levels"]
        )
        extra = f", left at {unit['left_at_s']:.3f} s" if unit.get("left_at_s") else ""
        lines.append(f"unit {name:12s} kW per level: {powers}{extra}")
    balance = metrics["energy_balance"]["relative"]
    lines.append(f"energy balance residual: {balance:.2e} of the energy exchanged")
    coupling = metrics["energy_balance"].get("coupling_relative")
    if coupling is not None:  # switching units: their coupling's hold, counted apart
        lines.append(f"switching units' coupling: {coupling:.2e} of the energy exchanged")
    lines.append("verdict: " + ("passed" if metrics["verdict"]["passed"] else "FAILED"))
    return lines


def event_table(result: GridResult) -> list[dict]:
    """Per event (each level after the first): the pilot node's and the lowest node's
    dip, the pilot's overshoot and settling (±1 % of v_ref with restoration, else of
    the level it settles at)."""
    grid, t = result.grid, result.t
    v = node_voltages(result)
    pilot = v[:, grid.node_names.index(grid.pilot)]
    band = SETTLING_BAND * grid.params.v_ref
    rows = []
    for a, b in levels(result)[1:]:
        w = (t >= a) & (t < b)
        before = pilot[(t < a) & (t >= a - 1e-3)]
        v0 = float(np.nanmean(before)) if before.size else math.nan
        steady = pilot[(t >= b - 5e-3) & (t < b)]
        level = float(np.nanmean(steady)) if np.any(np.isfinite(steady)) else math.nan
        target = grid.params.v_ref if grid.params.restoration else level
        s = settling(t, pilot, a, b, target, band) if math.isfinite(target) else math.inf
        rows.append({
            "t_s": a,
            "pilot_dip_V": v0 - float(np.nanmin(pilot[w])) if np.any(w) else None,
            "pilot_overshoot_V": float(np.nanmax(pilot[w])) - level if np.any(w) else None,
            "lowest_node_V": float(np.nanmin(v[w])) if np.any(w) else None,
            "pilot_steady_V": level if math.isfinite(level) else None,
            "settling_ms": 1e3 * s if math.isfinite(s) else None,
        })  # fmt: skip
    return rows


def compare_command(
    source: str,
    out: Path,
    default_out: bool,
    controllers: str | None = None,
    plots: bool = True,
    echo: Callable[[str], None] = print,
    model: str | None = None,
) -> list[str]:
    """``pmsg-nmpc compare`` on a grid: the same grid with each sharing law and outer
    controller (``VARIANTS``, or with ``controllers`` each named controller with droop
    and, for an NMPC, coordinated), side by side: dip and settling at each event."""
    grid = load_grid(source).with_model(model)
    variants = list(VARIANTS)
    if controllers:
        variants = []
        for name in (c.strip() for c in controllers.split(",") if c.strip()):
            if name not in REGISTRY:
                raise ParameterError(f"--controllers: unknown controller {name!r}")
            variants.append((f"droop-{name}", "droop", name))
            if REGISTRY[name].nlp:
                variants.append((f"coordinated-{name}", "coordinated", name))
    out_dir = out / grid.name if default_out else out
    results, table, failed = {}, [], []
    for label, sharing, controller in variants:
        echo(f"running {label}")
        g = replace(grid, params=replace(grid.params, sharing=sharing))
        g = replace(g, generators=tuple(
            replace(u, scenario=replace(u.scenario, controller=controller)) for u in g.generators
        ))  # fmt: skip
        result, metrics = run_grid(g)
        results[label] = result
        events = event_table(result)
        table.append({
            "variant": label, "sharing": sharing, "controller": controller,
            "events": events, "energy_balance": metrics["energy_balance"]["relative"],
            "passed": metrics["verdict"]["passed"],
            "failed": [c["name"] for c in metrics["verdict"]["checks"] if not c["passed"]],
        })  # fmt: skip
        failed += [f"{label}: {name}" for name in table[-1]["failed"]]
    writers: dict[str, Callable] = {
        "comparison.json": json_writer({"grid": grid.name, "runs": table})
    }
    writers["comparison.csv"] = lambda p: _write_table_csv(p, table)
    if plots:
        writers.update(figure_writers(results, "grid_compare"))
    write_atomically(out_dir, writers, kind="compare", run={"grid": grid.name})
    for line in comparison_lines(table):
        echo(line)
    echo(f"wrote {out_dir}")
    return failed


def comparison_lines(table: list[dict]) -> list[str]:
    head = f"{'variant':18s} {'event (s)':>9s} {'dip (V)':>8s} {'lowest (V)':>10s}"
    head += f" {'settle (ms)':>11s} {'settles at (V)':>14s}"
    lines = [head]
    for row in table:
        for e in row["events"]:
            settle = "-" if e["settling_ms"] is None else f"{e['settling_ms']:.1f}"
            dip = "-" if e["pilot_dip_V"] is None else f"{e['pilot_dip_V']:.1f}"
            low = "-" if e["lowest_node_V"] is None else f"{e['lowest_node_V']:.1f}"
            at = "-" if e["pilot_steady_V"] is None else f"{e['pilot_steady_V']:.1f}"
            lines.append(
                f"{row['variant']:18s} {e['t_s']:9.3f} {dip:>8s} {low:>10s} {settle:>11s} {at:>14s}"
            )
        lines.append(f"{row['variant']:18s} verdict {'passed' if row['passed'] else 'FAILED'}")
    return lines


def _write_table_csv(path: Path, table: list[dict]) -> None:
    rows = [
        (r["variant"], e["t_s"], e["pilot_dip_V"], e["pilot_overshoot_V"], e["lowest_node_V"],
         e["settling_ms"], e["pilot_steady_V"])
        for r in table for e in r["events"]
    ]  # fmt: skip
    with path.open("w") as fh:
        fh.write(
            "variant,event_s,pilot_dip_V,pilot_overshoot_V,lowest_node_V,settling_ms,"
            "pilot_steady_V\n"
        )
        for row in rows:
            fh.write(",".join("" if x is None else str(x) for x in row) + "\n")
