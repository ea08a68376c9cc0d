"""The robustness Monte Carlo with and without adaptation, classified by capability.

    pmsg-nmpc sweep sweeps/adaptive_robustness.toml --out results/adaptive_robustness
    python benchmarks/adaptive_monte_carlo.py results/adaptive_robustness
    python benchmarks/adaptive_monte_carlo.py results/saturated_robustness \\
        --spec sweeps/saturated_robustness.toml

For every run of the sweep folder: is the load within the plant's capability (every load
level at most the largest power the plant's own static optimum delivers to the bus at
v_ref and the level's speed, copper loss included: ``max_deliverable_power`` of the
plant's machine, or ``max_deliverable_power_saturated`` of its flux map when the plant is
saturated), and if so, was it held (no trip, regulation held, the bus inside
[v_min, v_max]) with every event settled within ±1 % in ``SETTLING_MS``? Prints, per
case, ``nmpc.adapt`` and ``current_loop.integral_action``: the draws beyond capability
(reported as such, not as lost regulation), the draws within it, and of those the ones
held with settling ≤ 15 ms, the ones held but settling slower, and the ones lost.

Where the sweep kept its time series (``keep_timeseries``), a draw within capability at
v_ref is also judged in its steps: a constant-power load stepped up near the capability
edge draws the bus down before the currents reach their new point, and the machine's
capability falls with the voltage. When at the step's low point (the lowest v_dc within
``STEP_WINDOW_S`` of the step: the currents reach their new point or their limit within
it in every run of the shipped sweeps) the drive can no longer deliver the load, the bus
keeps falling: the drive's capability there is the plant's static optimum with the
voltage its current loop lets a reference at the current limit use, ``GOVERN_VOLTAGE`` of
the modulator's circle (the rest is the loop's room to move the current). Such a draw is
counted as beyond capability in the step, apart from the others.
"""

from __future__ import annotations

import argparse
import functools
from collections import defaultdict
from pathlib import Path

import numpy as np

from pmsg_nmpc.control.current_loop.controller import GOVERN_VOLTAGE
from pmsg_nmpc.plant.saturation import max_deliverable_power_saturated
from pmsg_nmpc.sim.build import max_deliverable_power
from pmsg_nmpc.sweep.report import current_rows
from pmsg_nmpc.sweep.run import plan
from pmsg_nmpc.sweep.spec import load_sweep

SETTLING_MS = 15.0
STEP_WINDOW_S = 0.5e-3  # one outer period after a load step


@functools.lru_cache(maxsize=4096)
def _saturated_capability(magnetics, r_s: float, i_peak: float, omega_r: float, v_dc: float):
    return max_deliverable_power_saturated(magnetics, r_s, i_peak, omega_r, v_dc)[0]


def capability(scenario, speed_rpm: float, v_dc: float) -> float:
    """The largest power (W) the plant's own static optimum delivers to the bus at v_dc
    (V) and speed_rpm, copper loss included: its flux map's where it is saturated."""
    machine = scenario.plant_machine
    if scenario.plant_saturation is None:
        return max_deliverable_power(machine, speed_rpm, v_dc, include_rs=True)
    omega_r = machine.omega_r(speed_rpm)
    return _saturated_capability(
        scenario.plant_magnetics, machine.r_s, machine.i_peak, omega_r, float(v_dc)
    )


def levels(scenario) -> list[tuple[float, float, float]]:
    """(start (s), speed (rpm), power at v_ref (W)) of every load level."""
    bus = scenario.plant_bus
    out = []
    for t_s, segment in scenario.load.segments:
        power = bus.v_ref * segment.current(bus.v_ref) + bus.v_ref**2 / bus.R
        out.append((float(t_s), scenario.speed.rpm(t_s), power))
    return out


def within_capability(scenario) -> bool:
    """Every load level deliverable by the plant's own static optimum at v_ref."""
    v_ref = scenario.plant_bus.v_ref
    return all(p <= capability(scenario, n, v_ref) for _, n, p in levels(scenario))


def step_low_points(scenario, t: np.ndarray, v_dc: np.ndarray) -> list[tuple[float, float, float]]:
    """(speed (rpm), power (W), the lowest v_dc (V) within STEP_WINDOW_S of its start) of
    every load level that raises the load (a step up)."""
    out = []
    previous = None
    for t_s, speed, power in levels(scenario):
        if previous is not None and power > previous:
            window = (t >= t_s) & (t <= t_s + STEP_WINDOW_S)
            out.append((speed, power, float(v_dc[window].min())))
        previous = power
    return out


def within_step_capability(scenario, t: np.ndarray, v_dc: np.ndarray) -> bool:
    """Every step up deliverable at its low point by the drive: the plant's static
    optimum within GOVERN_VOLTAGE of the modulator's circle at that voltage."""
    share = GOVERN_VOLTAGE * scenario.current_loop.d_max
    lows = step_low_points(scenario, t, v_dc)
    return all(power <= capability(scenario, n, share * v_low) for n, power, v_low in lows)


def outcome(row: dict, scenario) -> str:
    """ "held" (no trip, regulation held, the bus inside [v_min, v_max], every event
    settled within ±1 % in SETTLING_MS), "slow" (all that but a slower settling) or
    "lost"."""
    bus = scenario.plant_bus
    inside = (
        row["status"] == "ok"
        and row.get("v_dc_min_V") is not None
        and bus.v_min <= row["v_dc_min_V"]
        and row["v_dc_max_V"] <= bus.v_max
    )
    if not inside:
        return "lost"
    settled = row.get("settling_ms") is not None and row["settling_ms"] <= SETTLING_MS
    return "held" if settled else "slow"


def held(row: dict, scenario) -> bool:
    return outcome(row, scenario) == "held"


def bus_voltage(out: Path, key: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, v_dc) of a run whose time series the sweep kept, or None."""
    path = out / "timeseries" / f"{key}.parquet"
    if not path.is_file():
        return None
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=["t_s", "v_dc_V"])
    return table.column("t_s").to_numpy(), table.column("v_dc_V").to_numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the sweep's results folder")
    ap.add_argument("--spec", default="sweeps/adaptive_robustness.toml")
    args = ap.parse_args()
    _, rows = current_rows(args.out)
    points, _ = plan(load_sweep(args.spec))
    scenario_of = {p.key: p.scenario for p in points}
    # per group: draws, beyond at v_ref, beyond in a step, within, held, slow, lost
    tally: dict[tuple, list[int]] = defaultdict(lambda: [0] * 7)
    steps_judged = True
    for row in rows:
        sc = scenario_of[row["key"]]
        counts = tally[(sc.name, sc.nmpc.adapt, sc.current_loop.integral_action)]
        counts[0] += 1
        if not within_capability(sc):
            counts[1] += 1
            continue
        series = bus_voltage(args.out, row["key"])
        steps_judged &= series is not None
        if series is not None and not within_step_capability(sc, *series):
            counts[2] += 1
            continue
        counts[3] += 1
        counts[4 + ("held", "slow", "lost").index(outcome(row, sc))] += 1
    step = "beyond it in a step" if steps_judged else "beyond it in a step (not judged)"
    print(
        "| case | adapt | integral action | draws | beyond capability at v_ref "
        f"| {step} | within | held, settling ≤ 15 ms | settling > 15 ms | lost |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    on = {True: "on", False: "off"}
    for (case, adapt, integral), counts in sorted(tally.items()):
        n, beyond, in_step, within, ok, slow, lost = counts
        share = f"{ok} / {within} ({100 * ok / within:.0f} %)" if within else "—"
        in_step_text = str(in_step) if steps_judged else "—"
        print(
            f"| {case} | {on[adapt]} | {on[integral]} | {n} | {beyond} | {in_step_text} "
            f"| {within} | {share} | {slow} | {lost} |"
        )


if __name__ == "__main__":
    main()
