"""A reproducible search of the NMPC's weights against the best real-time PI.

    python studies/nmpc_tuning.py [--scenarios case1,case2] [--model averaged]
        [--q-v 0.1,1,10,100] [--q-e 9000,90000,900000] [--r 0.1,0.01] [--horizons 10]
        [--figure docs/figures/nmpc_tuning.png]

Every combination of Q = diag(Q_v, Q_e), R = r I and the horizon N runs on every
scenario (``run_comparison``, the NMPC with its real-time deadline, as it runs in real
time: ``REAL_TIME_DEADLINE_SHARE``); ``pi-mtpa`` runs
once per scenario as the reference. Per candidate and scenario: the largest deviation of
v_dc over the events (the dip), the slowest ±1 % settling, the copper loss, the largest
step of the references between two outer periods (|Δu|, A) and the steady states
against the PI's. Printed: a Markdown table, each candidate marked where it beats the PI
on every scenario (smaller dip, shorter settling, steady states within 0.5 A, no more
copper loss); drawn: dip against settling per scenario, the colour |Δu|, the PI a star.

To re-tune for your machine, pass your own scenario files (``--scenarios my_case.toml``,
their ``[machine]`` and ``[bus]``) and read the table: the search has no knowledge of the
BMW i3 beyond the shipped cases.
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pmsg_nmpc.compare import run_comparison  # noqa: E402
from pmsg_nmpc.control.nmpc.formulation import REAL_TIME_DEADLINE_SHARE  # noqa: E402
from pmsg_nmpc.scenario import load_scenario  # noqa: E402


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def reference_step(result, T_s_inner: float, T_s_outer: float) -> float:
    """Largest change of the dq references between two outer periods (A)."""
    every = int(round(T_s_outer / T_s_inner))
    i_d, i_q = result["i_d_ref"][::every], result["i_q_ref"][::every]
    return float(np.max(np.hypot(np.diff(i_d), np.diff(i_q)))) if len(i_d) > 1 else 0.0


def figures(row, result, scenario) -> dict:
    devs = [d for d in row.v_dc_dev_max_V if d is not None]
    settles = row.settling_time_ms
    slowest = None if not settles or None in settles else max(settles)
    return {
        "dip": max(devs) if devs else None,
        "settle": slowest,
        "copper": row.copper_loss_J,
        "ss": row.i_abs_ss_A,
        "du": reference_step(result, scenario.current_loop.T_s, scenario.nmpc.T_s),
        "lost": row.regulation_lost,
    }


def same_steady_state(nmpc: dict, pi: dict) -> bool:
    """Every level's steady |i| within 0.5 A of the PI's."""
    return all(
        a is not None and b is not None and abs(a - b) <= 0.5
        for a, b in zip(nmpc["ss"], pi["ss"], strict=True)
    )


def beats(nmpc: dict, pi: dict) -> bool:
    """Smaller dip, shorter settling, the same steady states (0.5 A), no more copper loss
    (1e-3 J: the runs' own resolution)."""
    if nmpc["lost"] or nmpc["dip"] is None or nmpc["settle"] is None or pi["settle"] is None:
        return False
    same = same_steady_state(nmpc, pi)
    return (
        nmpc["dip"] < pi["dip"]
        and nmpc["settle"] < pi["settle"]
        and same
        and nmpc["copper"] <= pi["copper"] + 1e-3
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="case1,case2")
    parser.add_argument("--model", default="averaged")
    parser.add_argument("--q-v", default="0.1,1,10,100")
    parser.add_argument("--q-e", default="9000,90000,900000")
    parser.add_argument("--r", default="0.1,0.01")
    parser.add_argument("--horizons", default="10")
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/nmpc_tuning.png"))
    args = parser.parse_args()
    scenarios = [load_scenario(s).with_options(model=args.model) for s in args.scenarios.split(",")]
    pi = {}
    for sc in scenarios:
        comparison = run_comparison(sc, ("pi-mtpa",))
        pi[sc.name] = figures(comparison.rows[0], comparison.results["pi-mtpa"], sc)
    grid = itertools.product(
        floats(args.q_v), floats(args.q_e), floats(args.r), [int(n) for n in floats(args.horizons)]
    )
    rows = []
    for q_v, q_e, r, n in grid:
        per = {}
        for sc in scenarios:
            weights = {"Q_diag": (q_v, q_e), "R_diag": (r, r), "N": n}
            nmpc = replace(sc.nmpc, deadline_share=REAL_TIME_DEADLINE_SHARE, **weights)
            tuned = replace(sc, nmpc=nmpc)
            comparison = run_comparison(tuned, ("nmpc",))
            per[sc.name] = figures(comparison.rows[0], comparison.results["nmpc"], tuned)
        same = all(same_steady_state(per[k], pi[k]) for k in per)
        rows.append(((q_v, q_e, r, n), per, same, all(beats(per[k], pi[k]) for k in per)))
    names = [sc.name for sc in scenarios]
    head = " | ".join(f"{k}: dip (V) / settle (ms) / Cu (J) / |Δu| (A)" for k in names)
    tail = "steady states = PI's (0.5 A) | beats pi-mtpa everywhere"
    print(f"| Q_v | Q_e | R | N | {head} | {tail} |")
    print("|" + "---|" * (6 + len(names)))

    def cell(f: dict) -> str:
        def fmt(x, spec):
            return "—" if x is None else format(x, spec)

        return (
            f"{fmt(f['dip'], '.1f')} / {fmt(f['settle'], '.2f')} / {fmt(f['copper'], '.3f')} "
            f"/ {f['du']:.0f}"
        )

    print(f"| pi-mtpa | | | | {' | '.join(cell(pi[k]) for k in names)} | | |")
    for (q_v, q_e, r, n), per, same, ok in rows:
        cells = " | ".join(cell(per[k]) for k in names)
        flags = f"{'yes' if same else 'no'} | {'yes' if ok else 'no'}"
        print(f"| {q_v:g} | {q_e:g} | {r:g} | {n} | {cells} | {flags} |")
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4), constrained_layout=True)
    axes = np.atleast_1d(axes)
    du_all = [per[k]["du"] for _, per, _, _ in rows for k in names]
    norm = plt.Normalize(min(du_all), max(du_all))
    for ax, k in zip(axes, names, strict=True):
        pts = [(per[k]["settle"], per[k]["dip"], per[k]["du"]) for _, per, _, _ in rows]
        pts = [p for p in pts if p[0] is not None and p[1] is not None]
        sc_plot = ax.scatter(
            *zip(*[(p[0], p[1]) for p in pts], strict=True),
            c=[p[2] for p in pts],
            norm=norm,
            cmap="viridis",
        )
        if pi[k]["settle"] is not None:
            ax.scatter(
                [pi[k]["settle"]], [pi[k]["dip"]], marker="*", s=200, color="C3", label="pi-mtpa"
            )
        ax.set_xlabel("slowest ±1 % settling (ms)")
        ax.set_ylabel("largest deviation (V)")
        ax.set_title(f"{k} ({args.model})")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.colorbar(sc_plot, ax=axes, label="largest reference step |Δu| (A)")
    fig.savefig(args.figure, dpi=120)


if __name__ == "__main__":
    main()
