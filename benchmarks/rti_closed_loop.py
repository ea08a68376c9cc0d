"""The closed loop of the board's real-time iteration against the converged codegen NMPC.

Runs case 1 and case 2 (averaged model, their load steps) twice in the same simulation:
with the Python board on the converged ``codegen`` backend (``make_board``) and with the
board the exported C mirrors, on the ``embedded`` backend's real-time iteration
(``export.board.reference_board``; the C board applies the same duties to ~1e-14). For
every load step: the bus's extreme (its dip, or its peak after a load drop) and the time
from the step until the bus is back within ±1 % of v_ref for good.

    python benchmarks/rti_closed_loop.py
"""

from __future__ import annotations

import numpy as np

from pmsg_nmpc.export.board import reference_board
from pmsg_nmpc.sim.build import make_board, run_with
from pmsg_nmpc.sim.scenario import load_scenario

BAND = 0.01  # ±1 % of v_ref


def events(scenario, result) -> list[tuple[float, float, float]]:
    """(step time s, extreme V, time back within the band ms) for each load step."""
    v_ref = scenario.bus.v_ref
    steps = [segment[0] for segment in scenario.load.segments][1:]
    t, v = result["t"], result["v_dc"]
    rows = []
    for k, t_step in enumerate(steps):
        t_end = steps[k + 1] if k + 1 < len(steps) else t[-1] + 1.0
        window = (t >= t_step) & (t < t_end)
        vw, tw = v[window], t[window]
        extreme = vw.min() if v_ref - vw.min() > vw.max() - v_ref else vw.max()
        outside = np.nonzero(np.abs(vw - v_ref) > BAND * v_ref)[0]
        back = (tw[outside[-1]] - t_step) * 1e3 if len(outside) else 0.0
        rows.append((t_step, float(extreme), float(back)))
    return rows


def main() -> None:
    print("| case | step at | codegen extreme V | back after ms | RTI extreme V | back after ms |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name in ("case1", "case2"):
        sc = load_scenario(name)
        converged = events(sc, run_with(sc, make_board(sc)))
        rti = events(sc, run_with(sc, reference_board(sc)))
        for (t_step, v_c, back_c), (_, v_r, back_r) in zip(converged, rti, strict=True):
            print(
                f"| {name} | {t_step * 1e3:.0f} ms | {v_c:.2f} | {back_c:.2f} | "
                f"{v_r:.2f} | {back_r:.2f} |"
            )


if __name__ == "__main__":
    main()
