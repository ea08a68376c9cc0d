"""The flux-map plant's inverse i(ψ): Newton on the map's splines against an inverse map
resampled once on a flux grid, by accuracy and speed; and what a map costs a run.

    python benchmarks/flux_map.py [--repeats 3] [--no-runs]

1. Accuracy and time per call of the currents of a flux, on 2000 random points of the
   current circle (|i| ≤ 400 A) of the shipped example map (the BMW i3 fit every 25 A),
   against the algebraic model it was tabulated from (its exact i(ψ)):
   - the model itself (explicit i(ψ));
   - Newton on the map's bicubic splines ψ(i), warm-started as the plants do (from the
     last solution moved by its inverse inductances; the points visited along a path
     of small flux steps, as RK4 stages do);
   - an inverse map: i(ψ) solved once by Newton at the nodes of a flux grid over the
     circle's image (N x N points) and interpolated by bicubic splines;
   - the plants' (``MapMagnetics``): the inverse map over the fluxes of the whole grid,
     ``INVERSE_POINTS`` per axis, Newton beyond it.
   Errors against the model (the map's interpolation error and the inverse's) and
   against Newton on the same map (the inverse's own).
2. Case 1 and case 2 in closed loop with the algebraic model and with the map
   (``[plant.saturation]`` and ``flux_map``), averaged and switching model: wall time
   (median of ``--repeats`` runs), the largest difference of the recorded currents and
   bus voltage between the two, and each event's dip and ±1 % settling.
"""

from __future__ import annotations

import argparse
import statistics
import time
from importlib.resources import files

import numpy as np
from scipy.interpolate import RectBivariateSpline

from pmsg_nmpc.plant.flux_map import INVERSE_POINTS, MapMagnetics, read_flux_map
from pmsg_nmpc.plant.saturation import SaturationParams, currents, fluxes

MAP = str(files("pmsg_nmpc.sim") / "scenarios" / "maps" / "bmw_i3_fit.csv")


def points(n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Currents along a random walk inside the current circle (steps of ≈ 0.5 A: the
    flux moves of one RK4 stage at load are smaller still)."""
    rng = np.random.default_rng(7)
    i = np.array([-62.0, -135.0])
    out = []
    for _ in range(n):
        step = rng.normal(0.0, 0.5, 2)
        if np.hypot(*(i + step)) <= 400.0:
            i = i + step
        out.append(i)
    a = np.array(out)
    return a[:, 0], a[:, 1]


def per_call(fn, args) -> float:  # type: ignore[no-untyped-def]
    t = time.perf_counter()
    for a in args:
        fn(*a)
    return (time.perf_counter() - t) / len(args) * 1e6


def inverse_map(flux_map, n: int) -> tuple[RectBivariateSpline, RectBivariateSpline]:  # type: ignore[no-untyped-def]
    """i(ψ) on an n x n flux grid over the image of the current circle, splined."""
    beta = np.linspace(-np.pi, np.pi, 721)
    edge_d, edge_q = flux_map.flux_array(400.0 * np.cos(beta), 400.0 * np.sin(beta))
    pd = np.linspace(edge_d.min(), edge_d.max(), n)
    pq = np.linspace(edge_q.min(), edge_q.max(), n)
    D, Q = np.meshgrid(pd, pq, indexing="ij")
    i_d, i_q = flux_map.currents_array(D, Q)
    assert np.isfinite(i_d).all() and np.isfinite(i_q).all()
    return RectBivariateSpline(pd, pq, i_d, s=0), RectBivariateSpline(pd, pq, i_q, s=0)


def accuracy_and_speed() -> None:
    p = SaturationParams()
    flux_map = read_flux_map(MAP)
    i_d, i_q = points()
    psi = [fluxes(float(a), float(b), p) for a, b in zip(i_d, i_q, strict=True)]
    exact = np.column_stack([i_d, i_q])
    last = [None]

    def newton(a: float, b: float) -> tuple[float, float]:  # warm-started, as a plant
        last[0] = flux_map.currents_and_inductances(a, b, last[0])[0]  # type: ignore[assignment]
        return last[0]  # type: ignore[return-value]

    reference = np.array([newton(*x) for x in psi])  # the exact inverse of the splines
    rows = [
        (
            "algebraic model, explicit i(psi)",
            0.0,
            None,
            per_call(lambda a, b: currents(a, b, p), psi),
        )
    ]
    rows.append(
        (
            "map, Newton on psi(i), warm start",
            np.abs(reference - exact).max(),
            0.0,
            per_call(newton, psi),
        )
    )
    for n in (40, 80, 120, 160):
        t = time.perf_counter()
        sd, sq = inverse_map(flux_map, n)
        build = time.perf_counter() - t

        def inverse(a: float, b: float, sd=sd, sq=sq) -> tuple[float, float]:
            return float(sd(a, b, grid=False)), float(sq(a, b, grid=False))

        got = np.array([inverse(*x) for x in psi])
        name = f"inverse map, {n} x {n} flux grid (built in {build:.2f} s)"
        own = np.abs(got - reference).max()
        rows.append((name, np.abs(got - exact).max(), own, per_call(inverse, psi)))
    magnetics = MapMagnetics(flux_map)
    got = np.array([magnetics.currents(*x) for x in psi])
    name = f"the plant's: inverse map, {INVERSE_POINTS} x {INVERSE_POINTS} over the map's fluxes"
    own = np.abs(got - reference).max()
    rows.append((name, np.abs(got - exact).max(), own, per_call(magnetics.currents, psi)))
    print("| i(psi) | error against the model (A) | against Newton (A) | per call (us) |")
    print("| --- | ---: | ---: | ---: |")
    for name, error, own, us in rows:
        own_text = "-" if own is None else f"{own:.2g}"
        print(f"| {name} | {error:.2g} | {own_text} | {us:.1f} |")


def runs(repeats: int) -> None:
    import tempfile
    from pathlib import Path

    from pmsg_nmpc import compute_metrics, load_scenario, run_scenario

    print()
    print(
        "| case, model | wall: algebraic, map (s) | largest difference i_d, i_q (A), "
        "v_dc (V) | dip (V), settling (ms): algebraic / map |"
    )
    print("| --- | ---: | ---: | ---: |")
    with tempfile.TemporaryDirectory() as folder:
        for case in ("case1", "case2"):
            text = (files("pmsg_nmpc.sim") / "scenarios" / f"{case}.toml").read_text()
            algebraic, mapped = Path(folder) / "alg.toml", Path(folder) / "map.toml"
            algebraic.write_text(text + "\n[plant.saturation]\n")
            mapped.write_text(text + f'\n[plant.saturation]\nflux_map = "{MAP}"\n')
            for model in ("averaged", "switching"):
                walls, results, events = {}, {}, {}
                for name, f in (("algebraic", algebraic), ("map", mapped)):
                    sc = load_scenario(f).with_options(model=model)
                    times = []
                    for _ in range(repeats):
                        t = time.perf_counter()
                        results[name] = run_scenario(sc)
                        times.append(time.perf_counter() - t)
                    walls[name] = statistics.median(times)
                    m = compute_metrics(results[name], sc.plant_machine, sc.plant_bus)
                    events[name] = " / ".join(
                        f"{e['v_dc_dev_max_V']:.2f}, {e['settling_time_ms']:.2f}"
                        for e in m["events"]
                    )
                a, b = results["algebraic"], results["map"]
                diff = [float(np.abs(a[k] - b[k]).max()) for k in ("i_d", "i_q", "v_dc")]
                print(
                    f"| {case}, {model} | {walls['algebraic']:.2f}, {walls['map']:.2f} | "
                    f"{diff[0]:.2g}, {diff[1]:.2g}, {diff[2]:.2g} | {events['algebraic']} "
                    f"// {events['map']} |"
                )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-runs", action="store_true")
    args = parser.parse_args()
    accuracy_and_speed()
    if not args.no_runs:
        runs(args.repeats)
