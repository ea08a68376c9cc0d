"""A constant-power step near the capability edge, judged at the step's low point.

benchmarks/adaptive_monte_carlo.py counts a draw that its plant's static optimum can
deliver at v_ref, but not at the low point its load step takes the bus to (with the
voltage the current loop lets a reference at the current limit use), as beyond
capability in the step, not as lost regulation: there the constant-power load asks more
than the drive gives, and the bus can only fall further. Two plants of
sweeps/adaptive_robustness_edge.toml (case 2 stepped to 130 kW, the adaptive tuned NMPC),
both deliverable at 540 V (137.0 and 143.4 kW): the first dips to ≈ 499 V, where the
drive gives 123.7 kW (129.0 kW with the whole voltage circle), and trips on
undervoltage; the second dips to ≈ 510 V, where the drive gives 132.4 kW, and is held.
"""

from __future__ import annotations

import importlib.util
from importlib.resources import files
from pathlib import Path

import numpy as np

from pmsg_nmpc.sim.build import make_board, run_with
from pmsg_nmpc.sim.scenario import load_scenario


def _classifier():
    path = Path(__file__).parents[1] / "benchmarks" / "adaptive_monte_carlo.py"
    spec = importlib.util.spec_from_file_location("adaptive_monte_carlo", path)
    assert spec is not None and spec.loader is not None
    mc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mc)
    return mc


def _edge_scenario(tmp_path: Path, name: str, plant: dict, c_bus: float):
    text = (files("pmsg_nmpc.sim") / "scenarios" / "case2.toml").read_text()
    for old, new in (
        ('controller = "nmpc"', 'controller = "nmpc-tuned"'),
        ("duration_s = 0.12", "duration_s = 0.06"),
        ("bus_power_kw = 81.0", "bus_power_kw = 130.0"),
    ):
        assert old in text
        text = text.replace(old, new)
    text += "\n[current_loop]\nintegral_action = true\n[nmpc]\nadapt = true\n[plant.machine]\n"
    text += "".join(f"{k} = {v!r}\n" for k, v in plant.items())
    text += f"[plant.bus]\nC = {c_bus!r}\n"
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    return load_scenario(f)


def test_the_step_s_low_point_decides_whether_the_bus_holds(tmp_path):
    mc = _classifier()
    weak = _edge_scenario(
        tmp_path,
        "weak",
        {"L_d": 1.021730e-04, "L_q": 2.389190e-04, "lambda_m": 0.03623527, "r_s": 4.32378e-3},
        1.080053e-3,
    )
    strong = _edge_scenario(
        tmp_path,
        "strong",
        {"L_d": 7.674994e-05, "L_q": 2.274592e-04, "lambda_m": 0.03319291, "r_s": 4.72477e-3},
        1.195205e-3,
    )
    outcome = {}
    for label, sc in (("weak", weak), ("strong", strong)):
        assert mc.within_capability(sc)  # deliverable at v_ref
        board = make_board(sc, sc.controller)
        result = run_with(sc, board)
        t, v = np.asarray(result["t"]), np.asarray(result["v_dc"])
        ((_, power, v_low),) = mc.step_low_points(sc, t, v)
        assert 490.0 < v_low < 515.0  # the step's dip, before the currents reach the limit
        outcome[label] = (mc.within_step_capability(sc, t, v), [tr.cause for tr in board.trips])
    assert outcome["weak"][0] is False and outcome["weak"][1] == ["undervoltage"]
    assert outcome["strong"] == (True, [])


def test_step_low_points_take_each_step_up_over_one_outer_period():
    mc = _classifier()
    sc = load_scenario("case2")  # 34 -> 81 -> 34 kW at 40 and 80 ms
    t = np.arange(0.0, 0.12, 25e-6)
    v = np.full_like(t, 540.0)
    v[(t >= 0.0402) & (t < 0.0404)] = 520.0  # inside the window after the step up
    v[(t >= 0.0410) & (t < 0.0412)] = 400.0  # after it: not the step's low point
    v[(t >= 0.0801) & (t < 0.0803)] = 300.0  # the step down is not judged
    ((n, power, v_low),) = mc.step_low_points(sc, t, v)
    assert (n, v_low) == (8000.0, 520.0) and abs(power - 81e3) < 1.0
