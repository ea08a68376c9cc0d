"""What a grid run shows: the energy balance, each unit's and each node's metrics, the
requirements applied per node and per unit, and the verdict."""

from __future__ import annotations

import math

import numpy as np

from pmsg_nmpc.grid.simulate import GridResult
from pmsg_nmpc.sim.metrics import SETTLING_BAND, STEADY_WINDOW_S
from pmsg_nmpc.sim.requirements import Check, _check


def energy_balance(result: GridResult) -> dict:
    """The grid's energy over the recorded run, from t = 0 to the last sample (J).

    sources (the machines' mechanical input −∫P_e, the batteries' chemical energy
    ∫v_oc i_b) = losses (copper, bleeders, cables, battery resistance) + loads + change
    of stored energy (capacitors, inductances, cables) + energy that left with a unit or
    an open cable. Every integral is a state of the network's RK4 (a switching unit's:
    ``grid.switching``'s quadrature of its switching intervals); ``relative`` is the
    residual over the energy the sources exchanged, |mechanical| + |chemical|. With
    switching units, ``coupling_J`` (what their plants delivered into their cables less
    what the network received from them: the coupling's hold) is counted as a loss and
    ``coupling_relative`` reports it over the same scale.
    """
    net, x = result.network, result.x
    if len(x) < 2:
        return {"relative": math.nan}
    d = {k: float(np.sum(x[-1, net.sl[k]] - x[0, net.sl[k]])) for k in net.sl if k.startswith("e_")}
    stored = float(result.stored[-1] - result.stored[0])
    departed = float(result.departed[-1] - result.departed[0])
    sources = d["e_mech"] + d["e_chem"]
    sinks = d["e_cu"] + d["e_bleed"] + d["e_load"] + d["e_cable"] + d["e_bat"] + d["e_dmp"]
    coupling = d.get("e_ext_out", 0.0) - d.get("e_ext_in", 0.0)
    residual = sources - sinks - stored - departed - coupling
    scale = abs(d["e_mech"]) + abs(d["e_chem"])
    extra = {}
    if "e_ext_in" in d:
        extra = {
            "coupling_J": coupling,
            "coupling_relative": coupling / scale if scale > 0 else math.nan,
        }
    return {
        "mechanical_J": d["e_mech"],
        "battery_chemical_J": d["e_chem"],
        "copper_loss_J": d["e_cu"],
        "bleeder_loss_J": d["e_bleed"],
        "cable_loss_J": d["e_cable"],
        "battery_loss_J": d["e_bat"],
        "damper_loss_J": d["e_dmp"],
        "loads_J": d["e_load"],
        "stored_change_J": stored,
        "departed_J": departed,
        "residual_J": residual,
        "relative": residual / scale if scale > 0 else math.nan,
        **extra,
    }


def levels(result: GridResult) -> list[tuple[float, float]]:
    """(start, end) of every level between the grid's events (s)."""
    end = float(result.t[-1]) if len(result.t) else 0.0
    edges = [0.0, *(t for t in result.grid.event_times if t < end), end]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def _window(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """The samples of the steady window (the last STEADY_WINDOW_S) of [start, end)."""
    return (t >= max(start, end - STEADY_WINDOW_S)) & (t < end)


def node_voltages(result: GridResult) -> np.ndarray:
    """Every node's voltage (V) per recorded sample, NaN once the node left the grid."""
    v = result.x[:, result.network.sl["v"]].copy()
    for g, left in enumerate(result.left_at):
        if left is not None:
            v[result.t >= left[0], g] = np.nan
    return v


def output_power(result: GridResult) -> np.ndarray:
    """Each generator's power into the grid at its DC link (W): v_k times the current
    its DC link delivers (the unit's recorded ``i_load``), NaN once it left."""
    n = len(result.t)
    p = np.full((n, len(result.units)), np.nan)
    for g, unit in enumerate(result.units):
        m = min(len(unit.data), n)
        p[:m, g] = unit["v_dc"][:m] * unit["i_load"][:m]
    return p


def battery_power(result: GridResult) -> np.ndarray:
    """Each battery converter's power into its node (W)."""
    net = result.network
    v = result.x[:, net.sl["v"]][:, net.bat_node]
    return v * result.x[:, net.sl["i_o"]]


def settling(t: np.ndarray, v: np.ndarray, start: float, end: float, target: float, band: float):
    """Time (s) after ``start`` from which v stays within target ± band until ``end``;
    inf if it never does, NaN without samples."""
    w = (t >= start) & (t < end)
    if not np.any(w):
        return math.nan
    tw, vw = t[w], v[w]
    outside = np.flatnonzero(np.abs(vw - target) > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(vw) - 1:
        return math.inf
    return float(tw[outside[-1] + 1] - start)


def grid_metrics(result: GridResult) -> dict:
    """Per node, per unit and per level: what the run showed (SI units, powers in kW)."""
    grid, t = result.grid, result.t
    v = node_voltages(result)
    p = output_power(result)
    pb = battery_power(result)
    band = SETTLING_BAND * grid.params.v_ref
    lv = levels(result)
    nodes = {}
    for n, name in enumerate(grid.node_names):
        col = v[:, n]
        per_level = []
        for a, b in lv:
            w = (t >= a) & (t < b)
            steady = _window(t, a, b)
            level = float(np.nanmean(col[steady])) if np.any(np.isfinite(col[steady])) else None
            target = grid.params.v_ref if grid.params.restoration else level
            per_level.append({
                "start_s": a,
                "v_min_V": _nan_none(np.nanmin(col[w])) if np.any(np.isfinite(col[w])) else None,
                "v_max_V": _nan_none(np.nanmax(col[w])) if np.any(np.isfinite(col[w])) else None,
                "v_steady_V": level,
                "settling_ms": None if target is None else _ms(
                    settling(t, col, a, b, target, band)
                ),
            })  # fmt: skip
        finite = np.isfinite(col)
        nodes[name] = {
            "v_min_V": _nan_none(np.min(col[finite])) if np.any(finite) else None,
            "v_max_V": _nan_none(np.max(col[finite])) if np.any(finite) else None,
            "levels": per_level,
        }
    units = {}
    for g, gen in enumerate(grid.generators):
        unit = result.units[g]
        i_abs = np.hypot(unit["i_d"], unit["i_q"]) if len(unit.data) else np.array([])
        shares = []
        for a, b in lv:
            s = _window(t, a, b)
            total = np.nansum(p[s], axis=1)
            ok = np.isfinite(p[s, g])
            shares.append({
                "start_s": a,
                "power_kW": float(np.mean(p[s, g][ok])) / 1e3 if np.any(ok) else None,
                "share": float(np.mean(p[s, g][ok] / total[ok])) if np.any(ok) else None,
            })  # fmt: skip
        left = result.left_at[g]
        units[gen.name] = {
            "type": "generator",
            "controller": gen.scenario.controller,
            "rating_kW": gen.rating / 1e3,
            "i_abs_max_A": float(np.max(i_abs)) if i_abs.size else None,
            "left_at_s": None if left is None else left[0],
            "left_because": None if left is None else left[1],
            "trips": [{"t_s": tr.t_s, "cause": tr.cause} for tr in unit.trips],
            "levels": shares,
        }
    net = result.network
    for b, bat in enumerate(grid.batteries):
        p_b, i_o = bat.params, result.x[:, net.sl["i_o"]][:, b]
        soc = result.x[:, net.sl["soc"]][:, b]
        at_limit = (result.i_cmd[:, b] >= p_b.i_discharge_max_A - 1e-9) | (
            result.i_cmd[:, b] <= -p_b.i_charge_max_A + 1e-9
        )
        units[bat.name] = {
            "type": "battery",
            "i_out_max_A": float(np.max(i_o)),
            "i_out_min_A": float(np.min(i_o)),
            "power_max_kW": float(np.max(pb[:, b])) / 1e3,
            "soc_start": float(soc[0]),
            "soc_end": float(soc[-1]),
            "at_current_limit_s": float(np.sum(at_limit) * (t[1] - t[0])) if len(t) > 1 else 0,
            "levels": [
                {"start_s": a, "power_kW": float(np.mean(pb[_window(t, a, b_), b])) / 1e3}
                for a, b_ in lv
            ],
        }
    return {
        "nodes": nodes,
        "units": units,
        "levels": [{"start_s": a, "end_s": b} for a, b in lv],
        "energy_balance": energy_balance(result),
        "capability": capability(result),
        "ended_early": result.ended_early,
        "wall_time_s": result.wall_time_s,
        "real_time_factor": (float(t[-1]) + grid.T_s) / result.wall_time_s if len(t) else None,
    }


def capability(result: GridResult) -> list[dict]:
    """At each level: the demand (the loads at v_ref, kW) against what the units in
    service can deliver (each generator's largest power at its speed and v_ref, each
    battery's discharge limit at v_ref while above its lowest charge over the level);
    where the demand exceeds it, the first load (in the file's order) whose addition
    exceeds it."""
    from pmsg_nmpc.sim.build import max_deliverable_power

    grid = result.grid
    v_ref = grid.params.v_ref
    out = []
    for a, b in levels(result):
        mid = 0.5 * (a + b)
        cap = 0.0
        for g, gen in enumerate(grid.generators):
            left = result.left_at[g]
            if left is None or left[0] > mid:
                sc = gen.scenario
                cap += max_deliverable_power(sc.plant_machine, sc.speed.rpm(mid), v_ref, True)
        soc = result.x[:, result.network.sl["soc"]]
        w = (result.t >= a) & (result.t < b)
        for k, bat in enumerate(grid.batteries):  # while above its lowest charge
            if np.any(w) and np.min(soc[w, k]) > bat.params.soc_min:
                cap += bat.params.i_discharge_max_A * v_ref
        cumulative, first_over = 0.0, None
        demand = []
        for load in grid.loads:
            pw = v_ref * load.profile.at(mid).current(v_ref)
            cumulative += pw
            demand.append((load.name, pw))
            if first_over is None and cumulative > cap:
                first_over = load.name
        out.append({
            "start_s": a,
            "demand_kW": cumulative / 1e3,
            "capability_kW": cap / 1e3,
            "exceeded_by": first_over,
            "loads_kW": {n: pw / 1e3 for n, pw in demand},
        })  # fmt: skip
    return out


def grid_checks(result: GridResult, metrics: dict) -> list[Check]:
    """The grid's requirements (``[requirements]``) applied to every node and unit."""
    grid, req, t = result.grid, result.grid.requirements, result.t
    low = grid.params.v_min if req.v_dc_min_V is None else req.v_dc_min_V
    high = grid.params.v_max if req.v_dc_max_V is None else req.v_dc_max_V
    v = node_voltages(result)
    checks = []
    if req.bus_bounds:
        for n, name in enumerate(grid.node_names):
            col = v[:, n]
            ok = np.isfinite(col)
            if not np.any(ok):
                continue
            margins = np.minimum(col[ok] - low, high - col[ok])
            k = int(np.argmin(margins))
            detail = f"node {name} within [{low:g}, {high:g}] V (worst {col[ok][k]:.1f} V)"
            if result.ended_early and n == 0:
                detail += "; the run ended early: a node left the floor/ceiling"
            checks.append(
                _check(f"node {name} bounds", float(margins[k]), "V", float(t[ok][k]), detail)
            )
    if req.settling_time_ms is not None:
        for name, node in metrics["nodes"].items():
            worst = max(
                (lv["settling_ms"] for lv in node["levels"][1:] if lv["settling_ms"] is not None),
                default=0.0,
            )
            detail = (
                f"node {name} settles within {req.settling_time_ms:g} ms (worst {worst:.1f} ms)"
            )
            checks.append(
                _check(f"node {name} settling", req.settling_time_ms - worst, "ms", None, detail)
            )
    for g, gen in enumerate(grid.generators):
        unit = result.units[g]
        trips = unit.trips
        if not req.trips_allowed:
            listed = ", ".join(f"{tr.cause} at {tr.t_s:.4f} s" for tr in trips)
            detail = f"unit {gen.name}: no protection trip" + (f" ({listed})" if trips else "")
            margin = -float(len(trips)) if trips else 0.0
            at = trips[0].t_s if trips else None
            checks.append(_check(f"unit {gen.name} trips", margin, "trips", at, detail))
        if len(unit.data):
            i_max = req.current_max_factor * gen.scenario.plant_machine.i_peak
            i_abs = float(np.max(np.hypot(unit["i_d"], unit["i_q"])))
            checks.append(
                _check(f"unit {gen.name} current", i_max - i_abs, "A", None,
                       f"unit {gen.name}: |i_dq| ≤ {i_max:.0f} A (worst {i_abs:.1f} A)")
            )  # fmt: skip
    for level in metrics["capability"]:
        if level["exceeded_by"] is not None:
            checks.append(
                _check("capability", level["capability_kW"] - level["demand_kW"], "kW",
                       level["start_s"],
                       f"from {level['start_s']:.3f} s the loads need {level['demand_kW']:.1f} kW, "
                       f"the units in service can deliver {level['capability_kW']:.1f} kW: load "
                       f"{level['exceeded_by']} exceeds the remaining capability")
            )  # fmt: skip
    return checks


def _ms(x: float) -> float | None:
    return None if not math.isfinite(x) else 1e3 * x


def _nan_none(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None
