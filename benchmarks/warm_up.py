"""The warm-up (``faults/warm_up``): the adaptive tuned NMPC against the fixed one and pi-mtpa.

    python benchmarks/warm_up.py [--figure docs/figures/warm_up.png]

Case 2's machine and loads (8000 rpm, 34 <-> 81 kW, four steps) while its magnets and
winding heat linearly from 20 °C to 120 °C over the 0.4 s run (``[plant.temperature]``
profiles), every controller designed from the 20 °C data. Controllers: ``adaptive``,
the scenario as shipped (``nmpc-tuned``, ``[nmpc] adapt``, the current loop's integral
action); ``fixed``, ``nmpc-tuned`` without either (as the preset ships); ``pi-mtpa``
without and with ``[pi] adapt`` (the current loop as shipped, no integral). Per event:
the dip (the overshoot of a load decrease) and the ±1 % settling time; per run: the
largest |mean v_dc - v_ref| over the last 1 ms of a level and, where the board learns,
the learnt λ_m at the run's end against the plant's. The figure: v_dc of each, and the
learnt λ_m against the plant's λ_m(t). One process, sequential runs.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from pmsg_nmpc.plant.temperature import machine_at
from pmsg_nmpc.sim.build import make_board, run_with
from pmsg_nmpc.sim.metrics import compute_metrics
from pmsg_nmpc.sim.scenario import Scenario, load_scenario

END_WINDOW_S = 1e-3


def variants(sc: Scenario) -> dict[str, tuple[Scenario, str]]:
    off = dataclasses.replace(
        sc,
        nmpc=dataclasses.replace(sc.nmpc, adapt=False),
        current_loop=dataclasses.replace(sc.current_loop, integral_action=False),
    )
    pi_adapt = dataclasses.replace(off, pi=dataclasses.replace(off.pi, adapt=True))
    return {
        "adaptive nmpc-tuned": (sc, "nmpc-tuned"),
        "fixed nmpc-tuned": (off, "nmpc-tuned"),
        "pi-mtpa": (off, "pi-mtpa"),
        "pi-mtpa, [pi] adapt": (pi_adapt, "pi-mtpa"),
    }


class LearntFlux:
    """Wraps the board's estimator update to keep its λ_m at every sample."""

    def __init__(self, adaptation) -> None:
        self.values: list[float] = []
        self._update = adaptation.update
        self._adaptation = adaptation
        adaptation.update = self.update

    def update(self, *args) -> None:
        self._update(*args)
        self.values.append(self._adaptation.estimate[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--figure", default=None, help="write the figure (PNG) here")
    args = ap.parse_args()
    sc = load_scenario("faults/warm_up")
    curves = {}
    print(
        "| controller | dip (V), settling (ms) per event | end error (V) | learnt λ_m (plant's) |"
    )
    print("| --- | --- | --- | --- |")
    for label, (scenario, controller) in variants(sc).items():
        board = make_board(scenario, controller)
        learnt = LearntFlux(board._adaptation) if board._adaptation is not None else None
        result = run_with(scenario, board)
        m = compute_metrics(result, scenario.plant_machine, scenario.plant_bus)
        t, v = np.asarray(result["t"]), np.asarray(result["v_dc"])
        end = max(
            abs(
                float(np.mean(v[(t > lv["t_end_s"] - END_WINDOW_S) & (t <= lv["t_end_s"])])) - 540.0
            )
            for lv in m["levels"]
        )
        events = " / ".join(
            f"{e['v_dc_dev_max_V']:.1f}, "
            + ("—" if e["settling_time_ms"] is None else f"{e['settling_time_ms']:.1f}")
            for e in m["events"]
        )
        plant_end = machine_at(
            scenario.machine, scenario.plant_temperature, scenario.duration
        ).lambda_m
        flux = "—" if learnt is None else f"{learnt.values[-1]:.5f} ({plant_end:.5f})"
        print(f"| {label} | {events} | {end:.3f} | {flux} |", flush=True)
        curves[label] = (t, v, learnt)
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
        for label, (t, v, _) in curves.items():
            ax1.plot(1e3 * t, v, lw=0.9, label=label)
        ax1.set_ylabel("v_dc (V)")
        ax1.set_ylim(500, 600)
        ax1.legend(fontsize=8, loc="upper right")
        ax1.set_title("warm-up: magnets and winding 20 → 120 °C over the run, case 2 loads")
        t_plant = np.linspace(0.0, sc.duration, 200)
        lam = [machine_at(sc.machine, sc.plant_temperature, x).lambda_m for x in t_plant]
        ax2.plot(1e3 * t_plant, 1e3 * np.asarray(lam), "k--", lw=1.2, label="plant λ_m(t)")
        for label, (t, _, learnt) in curves.items():
            if learnt is not None:  # one value per sample (no trip): the run's are the last
                tl = t[-len(learnt.values) :] if len(learnt.values) < len(t) else t
                vals = learnt.values[-len(tl) :]
                ax2.plot(1e3 * tl, 1e3 * np.asarray(vals), lw=0.9, label=f"learnt, {label}")
        ax2.set_ylabel("λ_m (mV·s)")
        ax2.set_xlabel("t (ms)")
        ax2.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.figure, dpi=110)
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
