"""The robustness Monte Carlo with and without adaptation, classified by capability.

    pmsg-nmpc sweep sweeps/adaptive_robustness.toml --out results/adaptive_robustness
    python benchmarks/adaptive_monte_carlo.py results/adaptive_robustness

For every run of the sweep folder: is the load within the plant's capability (every load
level at most the largest power the plant's own static optimum delivers to the bus at
v_ref and the level's speed, copper loss included: ``max_deliverable_power`` of the
plant's machine), and if so, was it held (no trip, regulation held, the bus inside
[v_min, v_max]) with every event settled within ±1 % in ``SETTLING_MS``? Prints, per
case, ``nmpc.adapt`` and ``current_loop.integral_action``, the draws within capability,
the share of them held with settling ≤ 15 ms, and the draws beyond capability (reported
as such, not as lost regulation).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

from pmsg_nmpc.sim.build import max_deliverable_power
from pmsg_nmpc.sweep.report import current_rows
from pmsg_nmpc.sweep.run import plan
from pmsg_nmpc.sweep.spec import load_sweep

SETTLING_MS = 15.0


def within_capability(scenario) -> bool:
    """Every load level deliverable by the plant's own static optimum at v_ref."""
    bus, machine = scenario.plant_bus, scenario.plant_machine
    for t_s, segment in scenario.load.segments:
        power = bus.v_ref * segment.current(bus.v_ref) + bus.v_ref**2 / bus.R
        speed = scenario.speed.rpm(t_s)
        if power > max_deliverable_power(machine, speed, bus.v_ref, include_rs=True):
            return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the sweep's results folder")
    ap.add_argument("--spec", default="sweeps/adaptive_robustness.toml")
    args = ap.parse_args()
    _, rows = current_rows(args.out)
    points, _ = plan(load_sweep(args.spec))
    scenario_of = {p.key: p.scenario for p in points}
    tally: dict[tuple, list[int]] = defaultdict(lambda: [0, 0, 0, 0])  # within, held, beyond, n
    for row in rows:
        sc = scenario_of[row["key"]]
        group = (sc.name, sc.nmpc.adapt, sc.current_loop.integral_action)
        counts = tally[group]
        counts[3] += 1
        if not within_capability(sc):
            counts[2] += 1
            continue
        counts[0] += 1
        bus = sc.plant_bus
        inside = (
            row["status"] == "ok"
            and row.get("v_dc_min_V") is not None
            and bus.v_min <= row["v_dc_min_V"]
            and row["v_dc_max_V"] <= bus.v_max
        )
        settled = row.get("settling_ms") is not None and row["settling_ms"] <= SETTLING_MS
        counts[1] += int(inside and settled)
    print(
        "| case | adapt | integral action | draws | within capability "
        "| held, settling ≤ 15 ms | beyond capability |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for (case, adapt, integral), (within, held, beyond, n) in sorted(tally.items()):
        share = f"{held} / {within} ({100 * held / within:.0f} %)" if within else "—"
        on = {True: "on", False: "off"}
        print(f"| {case} | {on[adapt]} | {on[integral]} | {n} | {within} | {share} | {beyond} |")


if __name__ == "__main__":
    main()
