"""Sweeps over a grid's unit parameters on Dask (the sweeps' client, ``sweep.run``).

    rows = sweep_grid(grid, {"g1.droop_V_per_kW": [0.1, 0.25], "battery.k_fast_A_per_V":
                             [2.0, 10.0]}, workers=2)

Every combination of the axes (their product) is one run, one ``distributed`` task in a
worker process (a ``LocalCluster``, or a running ``scheduler``); each returns one row:
the point, the verdict, the lowest and highest node voltage, the energy balance and each
generator's and battery's power over the last level. An axis names a parameter:

- ``grid.<field>``: a ``GridParams`` field (``restoration_rate_per_s``, ...);
- ``<generator>.droop_V_per_kW``, ``.rating_kw``, ``.trip_below_rpm``, ``.speed_rpm``
  (a constant speed), ``.controller``, ``.machine.<field>`` (the machine the board is
  designed from and the plant, alike);
- ``<battery>.<field>``: a ``BatteryParams`` field;
- ``<cable>.R_ohm``, ``<cable>.L_H``; ``<node>.C``, ``.R``, ``.damper_R_ohm``,
  ``.damper_C``;
- ``duration_s``: the run's duration (s).

``pmsg-nmpc sweep`` takes a sweep file whose ``base`` is a grid scenario: its ``[set]``,
``[grid]`` and ``[random]`` keys are these axis names (``expand_grid``), each point one
task of ``sweep.run`` and one row of the results folder (``grid_row``).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.grid.metrics import grid_checks, grid_metrics
from pmsg_nmpc.grid.model import (
    BatteryParams,
    Grid,
    GridParams,
    is_grid_source,
    load_grid,
    shipped_grids,
)
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.params import is_number
from pmsg_nmpc.sim.scenario import SpeedProfile
from pmsg_nmpc.sweep.spec import (
    BaseKind,
    Point,
    SweepSpec,
    _draws,
    point_label,
    register_base_kind,
    run_key,
)

_NODE_KEYS = {"C": "C", "R": "R", "damper_R_ohm": "damper_R", "damper_C": "damper_C"}
_CABLE_KEYS = {"R_ohm": "R", "L_H": "L"}


def with_parameter(grid: Grid, name: str, value: Any) -> Grid:
    """``grid`` with the parameter ``name`` (an axis name, see the module) set to ``value``."""
    if name == "duration_s":
        if not (is_number(value) and value > 0):
            raise ParameterError(f"duration_s = {value!r}: must be a positive number (s)")
        return replace(grid, duration=float(value))
    head, _, key = name.partition(".")
    if not key:
        raise ParameterError(f"axis {name!r}: must be <unit, cable, node or grid>.<parameter>")
    try:
        return _with(grid, head, key, value)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"axis {name!r} = {value!r}: {exc}") from None


def _with(grid: Grid, head: str, key: str, value: Any) -> Grid:
    if head == "grid":
        if key not in {f.name for f in fields(GridParams)}:
            raise ParameterError(f"axis grid.{key}: not a [grid] key")
        return replace(grid, params=replace(grid.params, **{key: value}))
    gens = [g.name for g in grid.generators]
    if head in gens:
        k = gens.index(head)
        g = grid.generators[k]
        sc = g.scenario
        if key == "droop_V_per_kW":
            g = replace(g, droop=float(value) / 1e3)
        elif key == "rating_kw":
            g = replace(g, rating=float(value) * 1e3)
        elif key == "trip_below_rpm":
            g = replace(g, trip_below_rpm=float(value))
        elif key == "speed_rpm":
            g = replace(g, scenario=replace(sc, speed=SpeedProfile(((0.0, float(value)),))))
        elif key == "controller":
            g = replace(g, scenario=replace(sc, controller=str(value)))
        elif key.startswith("machine."):
            machine = replace(sc.machine, **{key.split(".", 1)[1]: value})
            g = replace(g, scenario=replace(sc, machine=machine))
        else:
            raise ParameterError(f"axis {head}.{key}: not a generator parameter")
        units = list(grid.generators)
        units[k] = g
        return replace(grid, generators=tuple(units))
    bats = [b.name for b in grid.batteries]
    if head in bats:
        if key not in {f.name for f in fields(BatteryParams)}:
            raise ParameterError(f"axis {head}.{key}: not a battery parameter")
        k = bats.index(head)
        units_b = list(grid.batteries)
        units_b[k] = replace(units_b[k], params=replace(units_b[k].params, **{key: value}))
        return replace(grid, batteries=tuple(units_b))
    cables = [c.name for c in grid.cables]
    if head in cables and key in _CABLE_KEYS:
        k = cables.index(head)
        items = list(grid.cables)
        change: dict[str, Any] = {_CABLE_KEYS[key]: float(value)}
        items[k] = replace(items[k], **change)
        return replace(grid, cables=tuple(items))
    nodes = [n.name for n in grid.nodes]
    if head in nodes and key in _NODE_KEYS:
        k = nodes.index(head)
        items_n = list(grid.nodes)
        change_n: dict[str, Any] = {_NODE_KEYS[key]: float(value)}
        items_n[k] = replace(items_n[k], **change_n)
        return replace(grid, nodes=tuple(items_n))
    raise ParameterError(f"axis {head}.{key}: no unit, cable or node {head!r} with that parameter")


def points(grid: Grid, axes: dict[str, list[Any]]) -> list[tuple[dict[str, Any], Grid]]:
    """Every combination of the axes' values with its grid (checked before any run)."""
    names = list(axes)
    out = []
    for values in itertools.product(*(axes[n] for n in names)):
        point = dict(zip(names, values, strict=True))
        g = grid
        for name, value in point.items():
            g = with_parameter(g, name, value)
        out.append((point, g))
    return out


def run_grid_point(point: dict[str, Any], grid: Grid) -> dict[str, Any]:
    """One run's row (in a worker)."""
    result = simulate_grid(grid)
    metrics = grid_metrics(result)
    checks = grid_checks(result, metrics)
    row: dict[str, Any] = dict(point)
    lows = [n["v_min_V"] for n in metrics["nodes"].values() if n["v_min_V"] is not None]
    highs = [n["v_max_V"] for n in metrics["nodes"].values() if n["v_max_V"] is not None]
    row["passed"] = all(c.passed for c in checks)
    row["failed"] = [c.name for c in checks if not c.passed]
    row["v_node_min_V"] = min(lows) if lows else None
    row["v_node_max_V"] = max(highs) if highs else None
    row["energy_balance"] = metrics["energy_balance"]["relative"]
    for name, unit in metrics["units"].items():
        row[f"{name}_power_end_kW"] = unit["levels"][-1]["power_kW"] if unit["levels"] else None
    return row


def sweep_grid(
    grid: Grid,
    axes: dict[str, list[Any]],
    scheduler: str | None = None,
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """Run every point of ``axes`` on ``grid`` on Dask; one row per point, in order."""
    from pmsg_nmpc.sweep.run import dask_client

    todo = points(grid, axes)
    with dask_client(scheduler, workers) as client:
        futures = [client.submit(run_grid_point, p, g, pure=False) for p, g in todo]
        return list(client.gather(futures))


def parameter_value(grid: Grid, name: str) -> Any:
    """The value of the parameter ``name`` (an axis name) in ``grid``, in the axis's
    units (a relative draw's base)."""
    head, _, key = name.partition(".")
    if name == "duration_s":
        return grid.duration
    if head == "grid":
        return getattr(grid.params, key, None)
    for g in grid.generators:
        if g.name == head:
            sc = g.scenario
            if key.startswith("machine."):
                return getattr(sc.machine, key.split(".", 1)[1], None)
            simple = {
                "droop_V_per_kW": g.droop * 1e3, "rating_kw": g.rating / 1e3,
                "trip_below_rpm": g.trip_below_rpm, "speed_rpm": sc.speed.rpm(0.0),
                "controller": sc.controller,
            }  # fmt: skip
            return simple.get(key)
    for b in grid.batteries:
        if b.name == head:
            return getattr(b.params, key, None)
    for c in grid.cables:
        if c.name == head and key in _CABLE_KEYS:
            return getattr(c, _CABLE_KEYS[key])
    for n in grid.nodes:
        if n.name == head and key in _NODE_KEYS:
            return getattr(n, _NODE_KEYS[key])
    return None


def _grid_source(base: str, spec_path: Path) -> str:
    """A sweep file's base as ``load_grid`` takes it: a shipped name, or a path relative
    to the sweep file."""
    if base in shipped_grids():
        return base
    path = Path(base)
    return str(path if path.is_absolute() else spec_path.parent / path)


def is_grid_base(base: str, spec_path: Path) -> bool:
    """Whether a sweep file's base is a grid scenario (docs/microgrid.md)."""
    return is_grid_source(_grid_source(base, spec_path))


def expand_grid(spec: SweepSpec, model: str | None = None) -> list[Point]:
    """Every point of a sweep file on grid bases (grid × draws, as ``sweep.spec.expand``):
    ``[set]``, then the grid values, then the draws applied with ``with_parameter``;
    ParameterError naming the point before any run."""
    where = spec.where
    draws = _draws(spec)
    out: list[Point] = []
    for base in spec.bases:
        if not is_grid_base(base, spec.path):
            raise ParameterError(f"{where}: base {base!r}: every base of a grid sweep is a grid")
        grid = load_grid(_grid_source(base, spec.path)).with_model(model)
        for name, value in spec.fixed.items():
            grid = with_parameter(grid, name, value)
        for combo in itertools.product(*(a.values for a in spec.grid)):
            params: dict[str, Any] = {"base": base} if len(spec.bases) > 1 else {}
            params |= {a.path: v for a, v in zip(spec.grid, combo, strict=True)}
            for k in range(spec.samples):
                point = dict(params) | ({"sample": k} if spec.random else {})
                g = grid
                label = f"{where} point #{len(out)}"
                try:
                    for a, v in zip(spec.grid, combo, strict=True):
                        g = with_parameter(g, a.path, v)
                    for j, axis in enumerate(spec.random):
                        u = float(draws[k, j])
                        if axis.kind == "relative":
                            base_value = parameter_value(grid, axis.path)
                            if not is_number(base_value):
                                raise ParameterError(
                                    f"[random] {axis.path}: a relative draw needs a number "
                                    f"in the base, found {base_value!r}"
                                )
                            value = base_value * (1.0 + axis.a * (2.0 * u - 1.0))
                        elif axis.kind == "uniform":
                            value = axis.a + (axis.b - axis.a) * u
                        else:
                            value = axis.a + axis.b * u
                        point[axis.path] = value
                        g = with_parameter(g, axis.path, value)
                except ParameterError as exc:
                    raise ParameterError(f"{label} ({point_label(point)}): {exc}") from None
                out.append(Point(len(out), point, g, run_key(g), runner=grid_row))
    return out


def grid_row(grid: Grid, key: str, keep_timeseries: bool = False) -> dict[str, Any]:
    """One grid run's row of a sweep's results folder (in a worker): the columns of a
    one-generator run that a grid has (the verdict; the lowest and highest node voltage
    as ``v_dc_min_V``, ``v_dc_max_V``, ``dip_V``, ``overshoot_V``; the trips) and
    ``grid.energy_balance`` and ``grid.metrics_json`` (the run's metrics.json). With
    ``keep_timeseries`` the row carries the columns of the grid's timeseries.csv
    (``grid.run.timeseries``) as ``_timeseries`` and their names as
    ``_timeseries_columns``; the driver writes them and drops them from the row."""
    import json

    from pmsg_nmpc import __version__
    from pmsg_nmpc.io.result_files import json_safe, plain_json
    from pmsg_nmpc.sim.requirements import verdict
    from pmsg_nmpc.sweep.run import _captured_warnings, _worker_address

    start = time.perf_counter()
    row: dict[str, Any] = {
        "key": key, "status": "ok", "message": "", "worker": _worker_address(),
        "version": __version__, "scenario_json": json.dumps(plain_json(grid), sort_keys=True),
    }  # fmt: skip
    with _captured_warnings() as warnings:
        try:
            result = simulate_grid(grid)
            metrics = grid_metrics(result)
            judged = verdict(grid_checks(result, metrics))
        except Exception as exc:  # a run that fails is a row that says why
            row |= {"status": "error", "message": f"{type(exc).__name__}: {exc}"}
        else:
            v_ref = grid.params.v_ref
            lows = [n["v_min_V"] for n in metrics["nodes"].values() if n["v_min_V"] is not None]
            highs = [n["v_max_V"] for n in metrics["nodes"].values() if n["v_max_V"] is not None]
            trips = [
                {"unit": name, **trip}
                for name, unit in metrics["units"].items()
                for trip in unit.get("trips", [])
            ]
            v_min, v_max = (min(lows), max(highs)) if lows else (None, None)
            # settling: every node at every level after the first (an event starts each)
            settling = [
                lv["settling_ms"] for n in metrics["nodes"].values() for lv in n["levels"][1:]
            ]
            settled = bool(settling) and all(x is not None for x in settling)
            i_max = [u["i_abs_max_A"] for u in metrics["units"].values() if u.get("i_abs_max_A")]
            row |= {
                "status": "tripped" if trips else "regulation lost" if result.ended_early
                else "ok",
                "sim_wall_time_s": result.wall_time_s,
                "verdict.passed": judged["passed"],
                "verdict.failed": [c["name"] for c in judged["checks"] if not c["passed"]],
                "verdict_json": json.dumps(json_safe(judged["checks"])),
                "v_dc_min_V": v_min, "v_dc_max_V": v_max, "v_ref_V": v_ref,
                "dip_V": None if v_min is None else v_ref - v_min,
                "overshoot_V": None if v_max is None else v_max - v_ref,
                "settled": settled, "settling_ms": max(settling) if settled else None,
                "i_abs_max_A": max(i_max) if i_max else None,
                "ended_early": result.ended_early,
                "simulated_s": float(result.t[-1]) + grid.T_s if len(result.t) else 0.0,
                "trips_json": json.dumps(json_safe(trips)), "n_trips": len(trips),
                "grid.energy_balance": metrics["energy_balance"]["relative"],
                "grid.metrics_json": json.dumps(json_safe(metrics), sort_keys=True),
            }  # fmt: skip
            if keep_timeseries:
                from pmsg_nmpc.grid.run import timeseries

                series = timeseries(result)
                row["_timeseries"] = np.column_stack(list(series.values()))
                row["_timeseries_columns"] = tuple(series)
    row["warnings"] = warnings
    row["holds_bus"] = row["status"] == "ok"
    row["wall_time_s"] = time.perf_counter() - start
    return row


register_base_kind(BaseKind("grid", is_grid_base, expand_grid))
