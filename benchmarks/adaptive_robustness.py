"""The adaptive tuned NMPC against the best real-time PI on plants that are not the model.

    python benchmarks/adaptive_robustness.py [--cases case1,case2] [--model averaged]
        [--load-unmeasured] [--sensors-from SCENARIO] [--json FILE]

Both paper cases (averaged model by default), every controller designed from Table I, on
each plant:

- each single parameter ±20 % (L_d, L_q, λ_m, r_s of the machine, C of the bus);
- the pairs (L_q, λ_m) and (L_d, λ_m) at the four sign combinations of ±15 %;
- the saturated BMW i3 (``[plant.saturation]``, docs/saturation.md) with its magnets at
  20 °C and at 120 °C (the no-load flux ψ_f scaled by the remanence law of
  ``plant.temperature``, −0.12 %/K: the saturated plant does not take
  ``[plant.temperature]`` itself).

Controllers: ``adaptive`` is ``nmpc-tuned`` with ``[nmpc] adapt = true`` and the current
loop's integral action (without it the currents settle off their references on a
mismatched machine, whatever the outer loop plans); ``pi`` is the best of ``pi-mtpa``
with and without adaptation (``[pi] adapt``: its optimum table from the same flux
estimator) and with and without the current loop's integral action, four runs (the one
that holds the bus and settles its events sooner in total); ``tuned`` is the fixed
``nmpc-tuned`` as shipped, for reference. Per event: the largest deviation from v_ref
(the dip, or the overshoot of a load decrease) and the ±1 % settling time; per run:
max |i|/I_peak, the largest |mean v_dc - v_ref| over the last 1 ms of a level, and for
the adaptive run the largest error of its learnt flux (ψ_d, ψ_q at the last operating
point) against the plant's.

"wins" means: on every event a smaller dip and a faster settling than the PI, |i| ≤ 1.05
I_peak, the bus inside [v_min, v_max] and every level ending within 0.05 V of v_ref.
With ``--load-unmeasured`` every controller runs without a load-current sensor (the load
observer and its feed-forward, docs/load_observer.md); ``--sensors-from`` takes the
``[sensors]`` of a shipped scenario (``faults/sensor_noise_12bit``: 12-bit ADCs, 0.5 A /
0.5 V of noise). The summary line also gives the verdict on dip and settling alone, and
how far the v_dc sensor's own error puts a level end's 1 ms mean off v_ref (what a
controller holding its measurement's mean on v_ref would be judged by). Runs are
sequential (one process); the wall time is printed, not the point.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

from pmsg_nmpc.plant.saturation import SaturationParams, fluxes
from pmsg_nmpc.plant.temperature import magnet_flux
from pmsg_nmpc.sim.build import make_board, run_with
from pmsg_nmpc.sim.metrics import compute_metrics
from pmsg_nmpc.sim.scenario import Scenario, load_scenario

SINGLE = ("L_d", "L_q", "lambda_m", "r_s", "C")
PAIRS = (("L_q", "lambda_m"), ("L_d", "lambda_m"))
END_WINDOW_S = 1e-3  # a level's end: its last two outer periods


def plants() -> list[tuple[str, tuple, tuple, SaturationParams | None]]:
    """(label, machine changes, bus changes, saturation) of every plant."""
    out: list[tuple[str, tuple, tuple, SaturationParams | None]] = []
    for name in SINGLE:
        for sign in ("-", "+"):
            change = ((name, f"{sign}20%"),)
            machine, bus = ((), change) if name == "C" else (change, ())
            out.append((f"{name} {sign}20%", machine, bus, None))
    for a, b in PAIRS:
        for sa in ("+", "-"):
            for sb in ("+", "-"):
                change = ((a, f"{sa}15%"), (b, f"{sb}15%"))
                out.append((f"{a} {sa}15%, {b} {sb}15%", change, (), None))
    cold = SaturationParams()
    hot = dataclasses.replace(cold, psi_f=magnet_flux(cold.psi_f, 120.0))
    out.append(("saturated, magnets 20 °C", (), (), cold))
    out.append(("saturated, magnets 120 °C", (), (), hot))
    return out


def variant(
    sc: Scenario, machine, bus, saturation, adapt: bool, integral: bool, pi_adapt: bool = False
) -> Scenario:
    return dataclasses.replace(
        sc,
        plant_machine_changes=tuple(machine),
        plant_bus_changes=tuple(bus),
        plant_saturation=saturation,
        nmpc=dataclasses.replace(sc.nmpc, adapt=adapt),
        pi=dataclasses.replace(sc.pi, adapt=pi_adapt),
        current_loop=dataclasses.replace(sc.current_loop, integral_action=integral),
    )


def _pi_label(adapt: bool, integral: bool) -> str:
    """The best PI's variant: "(adapt.)" with adaptation, "(int.)" with the integral."""
    parts = [name for name, on in (("adapt.", adapt), ("int.", integral)) if on]
    return f" ({', '.join(parts)})" if parts else ""


def run(sc: Scenario, controller: str) -> dict:
    board = make_board(sc, controller)
    result = run_with(sc, board)
    m = compute_metrics(result, sc.plant_machine, sc.plant_bus)
    bus = sc.plant_bus
    row = {
        "dip_V": [e["v_dc_dev_max_V"] for e in m["events"]],
        "settle_ms": [e["settling_time_ms"] for e in m["events"]],
        "i_max_pu": m["i_abs_max_A"] / sc.machine.i_peak,
        "end_error_V": end_error(result, m["levels"], bus.v_ref),
        "end_sensor_error_V": end_sensor_error(result, m["levels"]),
        "v_range_V": (m["v_dc_min_V"], m["v_dc_max_V"]),
        "inside": bus.v_min <= m["v_dc_min_V"] and m["v_dc_max_V"] <= bus.v_max,
        "held": bool(m["regulation"]["held"]) and not m["trips"],
    }
    adaptation = getattr(board.outer, "adaptation", None)
    if adaptation is not None and adaptation.estimator.psi is not None:
        i_d, i_q = float(result["i_d"][-1]), float(result["i_q"][-1])
        if sc.plant_saturation is not None:
            psi = fluxes(i_d, i_q, sc.plant_saturation)
        else:
            p = sc.plant_machine
            psi = (p.L_d * i_d + p.lambda_m, p.L_q * i_q)
        est = adaptation.estimator.psi
        row["flux_error_pct"] = 100 * max(abs(est[k] / psi[k] - 1.0) for k in range(2))
    return row


def end_error(result, levels: list[dict], v_ref: float) -> float:
    """The largest |mean v_dc - v_ref| (V) over the last ``END_WINDOW_S`` of a level:
    the true bus voltage, averaged so that sensor noise (which moves the bus by ≈ 0.4 V
    rms with 12-bit sensors) does not decide it, a sample does not either."""
    t, v = np.asarray(result["t"]), np.asarray(result["v_dc"])
    worst = 0.0
    for lv in levels:
        window = (t > lv["t_end_s"] - END_WINDOW_S) & (t <= lv["t_end_s"])
        worst = max(worst, abs(float(np.mean(v[window])) - v_ref))
    return worst


def end_sensor_error(result, levels: list[dict]) -> float:
    """The largest |mean (v_dc measured - v_dc)| (V) over the same windows: how far the
    bus is from v_ref at a level's end when a controller holds the mean of what its
    v_dc sensor reads exactly at v_ref (0 with ideal sensors)."""
    t = np.asarray(result["t"])
    error = np.asarray(result["v_dc_meas"]) - np.asarray(result["v_dc"])
    worst = 0.0
    for lv in levels:
        window = (t > lv["t_end_s"] - END_WINDOW_S) & (t <= lv["t_end_s"])
        worst = max(worst, abs(float(np.mean(error[window]))))
    return worst


def _total_settle(row: dict) -> float:
    return sum(math.inf if s is None else s for s in row["settle_ms"])


def wins(a: dict, pi: dict) -> bool:
    events = zip(a["dip_V"], a["settle_ms"], pi["dip_V"], pi["settle_ms"], strict=True)
    faster = all(
        sa is not None and (sp is None or sa < sp) and da < dp for da, sa, dp, sp in events
    )
    ok = a["i_max_pu"] <= 1.05 and a["inside"] and a["end_error_V"] <= 0.05
    return faster and ok


def _events(row: dict) -> str:
    def one(d, s):
        return f"{d:.1f}, {'—' if s is None else f'{s:.1f}'}"

    return " / ".join(one(d, s) for d, s in zip(row["dip_V"], row["settle_ms"], strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="case1,case2")
    ap.add_argument("--model", default="averaged")
    ap.add_argument("--load-unmeasured", action="store_true", help="the load observer")
    ap.add_argument("--sensors-from", default=None, help="a scenario whose [sensors] to use")
    ap.add_argument("--json", default=None, help="write every row to this file")
    args = ap.parse_args()
    sensors = load_scenario(args.sensors_from).sensors if args.sensors_from else None
    t0 = time.perf_counter()
    rows = []
    print(
        "| case | plant | adaptive: dip (V), settling (ms) | best PI: dip, settling "
        "| fixed nmpc-tuned: dip, settling | max \\|i\\|/I_peak (adaptive, PI) "
        "| end error (V) (adaptive, PI) | flux error (%) | adaptive wins |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for case in args.cases.split(","):
        base = load_scenario(case).with_options(model=args.model)
        if args.load_unmeasured:
            base = dataclasses.replace(base, load_measured=False)
        if sensors is not None:
            base = dataclasses.replace(base, sensors=sensors)
        for label, machine, bus, saturation in plants():
            adaptive = run(variant(base, machine, bus, saturation, True, True), "nmpc-tuned")
            tuned = run(variant(base, machine, bus, saturation, False, False), "nmpc-tuned")
            pis = {
                (pa, integral): run(
                    variant(base, machine, bus, saturation, False, integral, pa), "pi-mtpa"
                )
                for pa in (False, True)
                for integral in (False, True)
            }
            best = min(pis, key=lambda k: (not pis[k]["held"], _total_settle(pis[k])))
            pi = pis[best]
            verdict = wins(adaptive, pi)
            rows.append(
                {"case": case, "plant": label, "adaptive": adaptive, "pi": pi,
                 "pi_adapt": best[0], "pi_integral_action": best[1], "tuned": tuned,
                 "pi_fixed": min((pis[(False, i)] for i in (False, True)),
                                 key=lambda r: (not r["held"], _total_settle(r))),
                 "wins": verdict}
            )  # fmt: skip
            rows[-1]["wins_fixed_pi"] = wins(adaptive, rows[-1]["pi_fixed"])
            flux = adaptive.get("flux_error_pct")
            print(
                f"| {case} | {label} | {_events(adaptive)} | {_events(pi)}"
                f"{_pi_label(*best)} | {_events(tuned)} "
                f"| {adaptive['i_max_pu']:.3f}, {pi['i_max_pu']:.3f} "
                f"| {adaptive['end_error_V']:.3f}, {pi['end_error_V']:.3f} "
                f"| {'—' if flux is None else f'{flux:.2f}'} | {'yes' if verdict else 'no'} |",
                flush=True,
            )
    n_win = sum(r["wins"] for r in rows)
    n_fixed = sum(r["wins_fixed_pi"] for r in rows)
    n_adapt = sum(r["pi_adapt"] for r in rows)
    # the verdict on dip and settling alone, as if every level ended on v_ref
    n_transient = sum(wins({**r["adaptive"], "end_error_V": 0.0}, r["pi"]) for r in rows)
    sensor = max(r[k]["end_sensor_error_V"] for r in rows for k in ("adaptive", "pi"))
    print(
        f"\nadaptive wins {n_win} of {len(rows)} against the best PI ({n_fixed} against the "
        f"best PI without adaptation; the best PI adapts on {n_adapt}; {n_transient} on dip "
        f"and settling alone); the v_dc sensor's own error of a level end's 1 ms mean: up "
        f"to {sensor:.3f} V; wall time {time.perf_counter() - t0:.0f} s"
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
