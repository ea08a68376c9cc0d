"""The unmeasured load: dip and settling against the observer's bandwidth.

    python studies/unmeasured_load.py [--bandwidths 1500,5000,8000] [--models averaged]

Case 1 (43.5 → 62.25 kW at 7000 rpm) without a load-current sensor: the load observer's
estimate goes to the NMPC at its samples and, through the load feed-forward, into the
current reference at every inner sample. Per bandwidth, with ideal sensors and with the
12-bit, 0.5 A / 0.5 V noise of ``faults/sensor_noise_12bit``: the dip after the step, the
±1 % settling, the NMPC fallbacks, the steady-state v_dc ripple (rms over the last 10 ms)
and the rms noise of i_q there. The first row is the measured load, for reference.
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from pmsg_nmpc import compute_metrics, load_scenario, run_scenario


def row(label: str, scenario) -> str:
    result = run_scenario(scenario)
    m = compute_metrics(result, scenario.plant_machine, scenario.plant_bus)
    event = m["events"][0]
    tail = result["t"] >= result["t"][-1] - 10e-3
    ripple = float(np.std(result["v_dc"][tail]))
    noise = float(np.std(result["i_q"][tail]))
    settle = event["settling_time_ms"]
    return (
        f"| {scenario.model} | {label} | {event['v_dc_dev_max_V']:.1f} | "
        f"{'not settled' if settle is None else f'{settle:.1f}'} | {m['outer_fallbacks']} | "
        f"{ripple:.2f} | {noise:.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bandwidths", default="1500,5000,8000")
    parser.add_argument("--models", default="averaged")
    args = parser.parse_args()
    noisy = load_scenario("faults/sensor_noise_12bit").sensors
    print(
        "| model | load current | dip (V) | ±1 % after (ms) | fallbacks | "
        "v_dc rms, last 10 ms (V) | i_q rms noise (A) |"
    )
    print("|---|---|---|---|---|---|---|")
    for model in args.models.split(","):
        base = load_scenario("faults/unmeasured_load").with_options(model=model)
        for sensors, noise in ((base.sensors, "ideal sensors"), (noisy, "12-bit, noisy")):
            measured = base.with_options(load_measured=True, sensors=sensors)
            print(row(f"measured, {noise}", measured))
            for bandwidth in (float(b) for b in args.bandwidths.split(",")):
                tuning = replace(base.load_observer, bandwidth=bandwidth)
                scenario = base.with_options(load_observer=tuning, sensors=sensors)
                print(row(f"observer {bandwidth:g} rad/s, {noise}", scenario))


if __name__ == "__main__":
    main()
