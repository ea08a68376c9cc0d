"""``[pi] adapt``: the PI baselines allocating with the machine the board's flux estimator
learns (the same estimator as ``[nmpc] adapt``).

Checked here: the allocation is rebuilt for the learnt machine only when the estimate
moves by more than its threshold (for ``pi-mtpa`` and ``pi-id0``); in closed loop the
learnt machine is the plant's to 2 % and adaptation settles the PI faster on a plant with
less magnet flux; off (the default) no estimator is built; the dead-time refusal.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from pmsg_nmpc import compute_metrics, load_scenario
from pmsg_nmpc.control.baselines import (
    Id0Allocation,
    MtpaAllocation,
    PiBaseline,
    PiParams,
)
from pmsg_nmpc.control.flux_estimator import RELEARN
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.params import bmw_i3
from pmsg_nmpc.sim.build import make_board, run_with


class _Estimate:
    """An estimator stand-in: ``estimate`` is whatever the test sets."""

    def __init__(self, estimate: tuple[float, float]) -> None:
        self.estimate = estimate


@pytest.mark.parametrize("allocation", [MtpaAllocation, Id0Allocation])
def test_the_allocation_follows_the_estimate_beyond_its_threshold(allocation):
    m = bmw_i3()
    bus = load_scenario("case1").bus
    pi = PiBaseline("pi", allocation(m), bus, PiParams(adapt=True))
    estimate = _Estimate((m.lambda_m * (1.0 + 0.5 * RELEARN), m.L_q))
    pi.use_estimates(estimate)  # type: ignore[arg-type]
    omega = m.omega_r(7000.0)
    before = pi.step(530.0, 50.0, omega)[:2]
    assert pi.allocation.machine is m  # within the threshold: not rebuilt
    estimate.estimate = (0.9 * m.lambda_m, 1.1 * m.L_q)
    pi.reset()
    after = pi.step(530.0, 50.0, omega)[:2]
    learnt = pi.allocation.machine
    assert (learnt.lambda_m, learnt.L_q) == estimate.estimate
    assert (learnt.L_d, learnt.r_s, learnt.i_peak) == (m.L_d, m.r_s, m.i_peak)
    # The same request from a machine with 10 % less magnet flux needs more current
    # (the allocation of the learnt machine, not the model's).
    assert math.hypot(*after) > 1.02 * math.hypot(*before)
    assert pi.allocation.currents(60e3, 530.0, omega) == allocation(learnt).currents(
        60e3, 530.0, omega
    )


def test_use_estimates_needs_the_switch_and_the_default_has_no_estimator():
    m = bmw_i3()
    pi = PiBaseline("pi", MtpaAllocation(m), load_scenario("case1").bus)
    with pytest.raises(ParameterError, match="adapt"):
        pi.use_estimates(_Estimate((m.lambda_m, m.L_q)))  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="adapt"):
        PiParams(adapt=1)  # type: ignore[arg-type]
    board = make_board(load_scenario("case2"), "pi-mtpa")
    assert board._adaptation is None and board.outer.adaptation is None
    sc = load_scenario("case1").with_options(model="switching")
    with pytest.raises(ParameterError, match=r"\[pi\] adapt.*dead_time_comp_s"):
        dataclasses.replace(sc, dead_time=2e-6, pi=PiParams(adapt=True))


def test_adaptation_settles_the_pi_s_load_increase_faster_on_a_machine_with_less_flux():
    # Case 2, magnets with 20 % less flux: the fixed pi-mtpa allocates from the model's
    # optimum and its integral makes up for the difference (the load increase settles in
    # 7.9 ms; 5.7 ms with the current loop's integral action, docs/robustness.md).
    # Adapting, its table and the current loop's decoupling are the plant's (λ_m and
    # L_q learnt to 2 %, the estimator's target): the increase settles faster than
    # either fixed variant, the load drop within 15 ms (slower than fixed: the
    # currents leave the voltage limit later, docs/robustness.md), every level ending
    # within 0.05 V of v_ref.
    sc = dataclasses.replace(load_scenario("case2"), plant_machine_changes=(("lambda_m", "-20%"),))
    settle = {}
    for adapt, integral in ((False, False), (False, True), (True, False)):
        run = dataclasses.replace(
            sc,
            pi=dataclasses.replace(sc.pi, adapt=adapt),
            current_loop=dataclasses.replace(sc.current_loop, integral_action=integral),
        )
        board = make_board(run, "pi-mtpa")
        result = run_with(run, board)
        metrics = compute_metrics(result, run.plant_machine, run.plant_bus)
        assert metrics["regulation"]["held"]
        settle[adapt, integral] = [e["settling_time_ms"] for e in metrics["events"]]
        if adapt:
            lam, L_q = board.outer.adaptation.estimate
            assert lam == pytest.approx(run.plant_machine.lambda_m, rel=0.02)
            assert L_q == pytest.approx(run.plant_machine.L_q, rel=0.02)
            assert board.outer.allocation.machine.lambda_m == pytest.approx(lam, rel=RELEARN)
            assert all(abs(lv["v_dc_end_V"] - sc.bus.v_ref) < 0.05 for lv in metrics["levels"])
    rise, drop = settle[True, False]
    assert rise is not None and drop is not None and drop <= 15.0, settle
    assert rise < settle[False, False][0] and rise < settle[False, True][0], settle
