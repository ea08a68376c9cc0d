"""The grid coupler: every generator's board, the batteries' converters and the network,
one 25 µs sample at a time.

Every inner sample each generator in service is measured by its sensors (its DC link's
voltage, its dq currents and the current its DC link delivers to the grid: the loads on
its node, its cables and a battery there), its board returns the duty, each battery's
converter gets its current command, and the whole network (``grid.network``: every
machine, node capacitor, cable and battery in one state) is advanced over the interval
with RK4 and everything held. The timing conventions are ``sim.loop``'s: speed sampled
once per outer period, each load's segment the one in force at the interval's midpoint,
the run ending where a node in service leaves [V_FLOOR_FRACTION v_min,
V_CEILING_FRACTION v_max].

Sharing (``GridParams.sharing``), both on the board as it is:

- droop: the board sees its DC-link voltage raised by m_k P_k - δ, so its outer
  controller, which brings what it sees to v_ref, holds v_k = v_ref - m_k P_k + δ
  (P_k its measured output power, low-passed with ``droop_filter_s``; δ the secondary
  restoration's integral of v_ref - v_pilot, zero without it); its outer controller
  gets its own measured output power as the load, as the current that carries it at
  the voltage it sees (v_k i_out,k / v_seen: its power balance stays the true one);
- coordinated: the same droop, and every generator's outer controller is told the load
  it must carry, its share α_k = rating_k / Σ ratings in service of the whole load
  measured at the loads and the nodes' bleeders, i_L,k = α_k P_D / v_seen (what the
  batteries deliver is not subtracted: the generators take the load at once, the
  batteries only the instant; a generator that leaves raises the others' α at once).

In both, each board is designed for the bus it sits on: its model's capacitance (the
NMPC's prediction model, the PI's energy) is its DC link's plus α_k of the other
nodes' and their dampers'.

A unit whose board trips (gates off) or that an event trips leaves the grid: its breaker
opens, the cables at its node open, and the energy it and they held leaves the balance
as "departed" (an open cable's ½ L i² is taken by its breaker). A switching unit whose
board samples inside the period (``grid.switching``) has integrated the period after a
trip's sample with the gates on before that sample (as ``sim.loop`` does), so its
protection's trip opens its breaker at the next sample.

Start-up: each generator's outer controller is pre-rolled on the reduced model with its
share of the first loads and of the grid's capacitance (``sim.loop.run_reduced_loop``),
then the whole grid runs for
``GridParams.preroll_s`` (a one-generator grid with ``preroll_s`` = 0.01 s does what
``sim.loop.simulate`` does, operation for operation: its results are the same numbers).
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from pmsg_nmpc.control.board import DriveController, StartState, outer_ratio
from pmsg_nmpc.errors import WiringError
from pmsg_nmpc.grid.coupler import CompiledSamples, eligible
from pmsg_nmpc.grid.model import Grid
from pmsg_nmpc.grid.network import SUBSTEPS, Network, load_args
from pmsg_nmpc.grid.switching import SwitchingUnits
from pmsg_nmpc.plant.loads import ConstantPowerLoad, Load, LoadProfile
from pmsg_nmpc.plant.machine import steady_state_duty
from pmsg_nmpc.plant.sensors import Measurement, Sensors
from pmsg_nmpc.sim.build import make_board
from pmsg_nmpc.sim.loop import (
    PREROLL_REDUCED_S,
    STEADY_CHECK_S,
    V_CEILING_FRACTION,
    V_FLOOR_FRACTION,
    _settled,
    run_reduced_loop,
)
from pmsg_nmpc.sim.result import COLUMNS, SimResult

_new = tuple.__new__
RESTORATION_LIMIT = 0.1  # |δ| ≤ this share of v_ref (anti-windup)


@dataclass(frozen=True)
class GridResult:
    """A grid run.

    ``units``: each generator's ``SimResult`` (its DC link as ``v_dc``, the current it
    delivers to the grid as ``i_load``), up to the sample it left the grid.
    ``t`` (s) and ``x`` (the network's state at each recorded sample, ``Network``'s
    layout); ``i_cmd`` (A, batteries' commands), ``p_meas`` (W, each generator's
    filtered measured power), ``delta`` (V, the restoration's shift).
    ``left_at``: per generator the time it left the grid (s) or None, and why.
    ``departed`` (J): the energy that left the grid with units and open cables, up to
    each recorded sample; ``stored`` (J): the energy stored in the part of the grid in
    service at each recorded sample (the energy integrals are states, in ``x``).
    ``compiled_samples``: how many of the run's samples (pre-roll included)
    ``grid.coupler`` ran in C.
    """

    grid: Grid
    units: tuple[SimResult, ...]
    t: np.ndarray
    x: np.ndarray
    i_cmd: np.ndarray
    p_meas: np.ndarray
    delta: np.ndarray
    departed: np.ndarray
    stored: np.ndarray
    left_at: tuple[tuple[float, str] | None, ...]
    ended_early: bool
    wall_time_s: float
    network: Network
    compiled_samples: int = 0


def share_load(alpha: float, loads: list[Load], bleed_w: float, v_ref: float) -> Load:
    """A generator's share of the first loads for its reduced-model pre-roll (a warm
    start; the whole grid's pre-roll follows): the constant-power load α (Σ P_j + the
    other nodes' bleeders), each load's power taken at v_ref. The share of one load
    with α = 1 and no other node is that load itself."""
    if alpha == 1.0 and len(loads) == 1 and bleed_w == 0.0:
        return loads[0]
    total = sum(v_ref * load.current(v_ref) for load in loads) + bleed_w
    return ConstantPowerLoad(alpha * total)


def shared_capacitance(grid: Grid) -> list[float]:
    """Each generator's share of the capacitance it sits on (F): the other nodes'
    capacitors and dampers, by rating; 0 on a grid of generator nodes only."""
    total_rating = sum(g.rating for g in grid.generators)
    other_c = sum(n.C + n.damper_C for n in grid.nodes)
    return [g.rating / total_rating * other_c if other_c else 0.0 for g in grid.generators]


def _boards(grid: Grid, controller: str | None) -> list[DriveController]:
    """Each generator's board, designed for the bus it sits on: its model's capacitance
    is its DC link's plus its share of the other nodes' (``shared_capacitance``)."""
    boards = []
    for g, extra in zip(grid.generators, shared_capacitance(grid), strict=True):
        sc = g.scenario
        if extra:
            sc = replace(sc, bus=replace(sc.bus, C=sc.bus.C + extra))
        boards.append(make_board(sc, controller))
    return boards


def simulate_grid(
    grid: Grid,
    controller: str | None = None,
    record_every: int = 1,
    progress: Callable[[float], None] | None = None,
    boards: list[DriveController] | None = None,
    compiled: bool = True,
) -> GridResult:
    """Run ``grid`` (``controller`` overrides every generator's outer controller).

    With ``compiled`` the samples run in C (``grid.coupler``: the outer controllers
    called back) when the grid qualifies; each generator's reduced pre-roll is
    ``sim.loop.run_reduced_loop``, whose bus steps run in C too: the same numbers,
    faster; without, the Python loop below."""
    wall0 = time.perf_counter()
    net = Network(grid)
    gens, P = grid.generators, grid.params
    G, N, B = net.G, net.N, net.B
    T_s = grid.T_s
    boards = boards if boards is not None else _boards(grid, controller)
    sensors = [Sensors(g.scenario.sensors, T_s) for g in gens]
    ratios = [outer_ratio(b.T_s_outer, T_s) for b in boards]
    lcm = math.lcm(*ratios)
    machines = [g.scenario.plant_machine for g in gens]
    buses = [g.scenario.plant_bus for g in gens]
    speeds = [g.scenario.speed.rpm for g in gens]
    n_run = round(grid.duration / T_s)
    v_low, v_high = V_FLOOR_FRACTION * P.v_min, V_CEILING_FRACTION * P.v_max
    node_index = {n: k for k, n in enumerate(grid.node_names)}
    pilot = node_index[grid.pilot]
    total_rating = sum(g.rating for g in gens)

    # Pre-roll 1: each generator's outer controller on the reduced model with its share.
    first = [ld.profile.at(0.0) for ld in grid.loads]
    bleed_w = sum(P.v_ref**2 / n.R for n in grid.nodes)
    n_pre = round(P.preroll_s / T_s / lcm) * lcm
    # the reduced pre-roll's bus: the DC link with its share of the grid's capacitance
    pre_buses = [
        replace(bus, C=bus.C + extra) if extra else bus
        for bus, extra in zip(buses, shared_capacitance(grid), strict=True)
    ]
    x = net.initial_state()
    sl = net.sl
    # generators with the switching model: their own plants (grid.switching)
    ext = SwitchingUnits(net) if net.external.any() else None
    omega = np.zeros(G)
    rpm = [0.0] * G
    t_sample = [float(getattr(b, "sample_delay", 0.0)) for b in boards]
    for k, (unit, board) in enumerate(zip(gens, boards, strict=True)):
        omega[k] = machines[k].omega_r(speeds[k](0.0))
        share = share_load(unit.rating / total_rating, first, bleed_w, P.v_ref)
        pre = run_reduced_loop(
            board.preroll_outer(), machines[k], pre_buses[k], speeds[k](0.0),
            LoadProfile.constant(share), PREROLL_REDUCED_S,
        )  # fmt: skip
        v_dc = pre.v_dc_end
        i_ref = (float(pre.i_d_ref[-1]), float(pre.i_q_ref[-1]))
        d_start = steady_state_duty(i_ref[0], i_ref[1], float(omega[k]), v_dc, machines[k])
        board.start(StartState(-n_pre * T_s, v_dc, i_ref, d_start, i_ref, True, True))
        if t_sample[k] > 0.0:  # the ADC inside the period (grid.switching, sim.loop)
            if ext is None or k not in ext.plants:
                raise WiringError(f"unit {unit.name}: only a switching plant samples there")
            if board.delay != 1 or not hasattr(board, "d_next"):
                raise WiringError(f"unit {unit.name}: a sample there needs delay 1 and d_next")
            ext.sample_inside(k, t_sample[k], d_start)
        x[sl["v"].start + k] = v_dc
        x[sl["i_d"].start + k] = i_ref[0]
        x[sl["i_q"].start + k] = i_ref[1]
    v_start = float(np.mean(x[sl["v"]][:G]))
    x[sl["v"].start + G : sl["v"].stop] = v_start
    x[sl["v_dmp"]] = v_start
    for s in sensors:
        s.reset()
    rotate = [not s.params.angle.is_ideal for s in sensors]

    u = net.inputs()
    u.omega[:] = omega
    starts = [[s for s, _ in ld.profile.segments] for ld in grid.loads]
    seg_now: list[Load | None] = [None] * net.Lj

    def set_loads(segs: list[Load]) -> None:
        for j, seg in enumerate(segs):
            if seg is not seg_now[j]:
                seg_now[j] = seg
                u.load_kind[j], u.load_value[j], u.load_knee[j] = load_args(seg)

    # What each generator's DC link delivers to the grid: its loads, cables, batteries.
    loads_at = [
        [j for j, ld in enumerate(grid.loads) if node_index[ld.node] == k] for k in range(G)
    ]
    out_cables = [[c for c in range(net.Cc) if net.cab_from[c] == k] for k in range(G)]
    in_cables = [[c for c in range(net.Cc) if net.cab_to[c] == k] for k in range(G)]
    bats_at = [[b for b in range(B) if net.bat_node[b] == k] for k in range(G)]

    def delivered(k: int, xs: np.ndarray) -> float:
        v = float(xs[k])
        i = 0.0
        for j in loads_at[k]:
            i = i + seg_now[j].current(v)  # type: ignore[union-attr]
        for c in out_cables[k]:
            i = i + float(xs[sl["i_c"].start + c])
        for c in in_cables[k]:
            i = i - float(xs[sl["i_c"].start + c])
        for b in bats_at[k]:
            i = i - float(xs[sl["i_o"].start + b])
        return i

    droop = np.array([g.droop for g in gens])
    use_offset = bool(np.any(droop > 0.0) or P.restoration)
    coordinated = P.sharing == "coordinated"
    a_droop = 1.0 - math.exp(-T_s / P.droop_filter_s)
    p_f = np.zeros(G)
    delta = 0.0
    bp = [b.params for b in grid.batteries]
    bat_node = [int(n) for n in net.bat_node]
    z = np.zeros(B)
    a_hb = np.array([1.0 - math.exp(-T_s / p.handback_s) for p in bp])
    theta = [0.0] * G
    events = list(grid.events)
    n_rec = -(-n_run // record_every)
    # the records: rows written in order, those kept read (np.empty: no page touched twice)
    rows = [np.empty((n_rec, len(COLUMNS))) for _ in range(G)]
    n_rows = [0] * G  # recorded samples of each generator
    stats: list[list] = [[] for _ in range(G)]
    lost_at: list[float | None] = [None] * G
    left_at: list[tuple[float, str] | None] = [None] * G
    in_band = [True] * G
    v_pre = np.full((G, n_pre), np.nan)
    grid_x = np.empty((n_rec, net.size))
    grid_cmd = np.empty((n_rec, B))
    grid_p = np.empty((n_rec, G))
    grid_delta = np.full(n_rec, np.nan)
    grid_dep = np.full(n_rec, np.nan)
    grid_on = np.zeros((n_rec, G + N), dtype=bool)  # generators and nodes in service
    t_rec = np.full(n_rec, np.nan)
    departed = 0.0
    ended_early = False
    report_every = max(n_run // 100, 1)
    first_step = True
    changes = sorted({s for st in starts for s in st})
    next_change = -math.inf  # the first recorded sample sets every load

    left_any = False  # has a unit left the grid (then only the nodes in service count)
    sampled = ext is not None and bool(ext.held)
    # units sampled inside the period whose protection tripped at the last sample: the
    # period after it was integrated with the gates on, so they leave at this sample
    tripped_before: list[int] = []

    def isolate(k: int, t: float, why: str) -> None:
        nonlocal departed, left_any
        left_any = True
        if not u.gen_on[k]:
            return
        departed += net.unit_energy(x, k)
        u.gen_on[k] = False
        u.node_on[k] = False
        for b in range(B):  # a battery on its node stops with it
            if net.bat_node[b] == k:
                x[sl["i_o"].start + b] = 0.0
        for c in range(net.Cc):
            if u.cable_on[c] and (net.cab_from[c] == k or net.cab_to[c] == k):
                open_cable(c)
        left_at[k] = (max(t, 0.0), why)

    def open_cable(c: int) -> None:
        nonlocal departed
        i = x[sl["i_c"].start + c]
        departed += 0.5 * float(net.cab_L[c]) * float(i) ** 2
        x[sl["i_c"].start + c] = 0.0
        u.cable_on[c] = False

    plain = [k for k in range(G, N) if math.isfinite(float(net.R[k]))]

    def _demand(v: np.ndarray) -> float:
        p = 0.0
        for j in range(net.Lj):
            n = int(net.load_node[j])
            if u.node_on[n]:
                p += float(v[n]) * seg_now[j].current(float(v[n]))  # type: ignore[union-attr]
        for n in plain:
            if u.node_on[n]:
                p += float(v[n]) ** 2 / float(net.R[n])
        return p

    gen_names = [g.name for g in gens]
    cable_names = [c.name for c in grid.cables]
    bat_names = [b.name for b in grid.batteries]

    # a constant speed is the same number at every sample (its first is this loop's)
    varying = [g for g in range(G) if not gens[g].scenario.speed.is_constant]

    def speed_sample(k: int) -> bool:
        """Every varying generator's speed at sample ``k`` (as the loop below samples
        it); whether one in service is below its underspeed trip."""
        t, tripped = k * T_s, False
        for g in varying:
            if k % ratios[g] == 0:
                rpm[g] = speeds[g](max(t, 0.0))
                u.omega[g] = machines[g].omega_r(rpm[g])
                tripped = tripped or bool(rpm[g] < gens[g].trip_below_rpm and u.gen_on[g])
        return tripped

    fast = None
    same_period = all(b.T_s == T_s for b in boards)
    averaged = not net.external.any()  # the C samples couple averaged generators only
    if compiled and same_period and averaged and eligible(boards, sensors, net._lib):
        arrays: dict[str, Any] = {
            "z": z, "a_hb": a_hb, "bp": np.zeros(7 * B), "p_f": p_f, "t_rec": t_rec,
            "rec_x": grid_x, "rec_cmd": grid_cmd, "rec_p": grid_p, "rec_delta": grid_delta,
            "rec_dep": grid_dep, "rec_on": grid_on, "rows": rows, "v_pre": v_pre,
            "bleed_R": np.array([float(net.R[n]) if n in plain else 0.0 for n in range(N)]),
        }  # fmt: skip
        settings = {
            "n_pre": n_pre, "record_every": record_every, "use_offset": use_offset,
            "coordinated": coordinated, "restoration": P.restoration, "pilot": pilot,
            "substeps": SUBSTEPS, "T_s": T_s, "v_ref": P.v_ref, "v_min": P.v_min,
            "v_max": P.v_max, "v_low": v_low, "v_high": v_high, "a_droop": a_droop,
            "rate": P.restoration_rate_per_s, "limit": RESTORATION_LIMIT * P.v_ref,
            "speed_varying": bool(varying),
        }  # fmt: skip
        fast = CompiledSamples(net, boards, sensors, arrays, settings, speed_sample, stats)
        shared: dict[str, Any] = {
            "theta": theta, "rpm": rpm, "in_band": in_band, "lost_at": lost_at,
            "n_rows": n_rows, "droop": [float(m) for m in droop],
            "rating": [g.rating for g in gens],
        }  # fmt: skip
    n_compiled = 0
    k_python = -n_pre  # a sample the C handed back (the first is this loop's)
    k = -n_pre - 1
    while k + 1 < n_run:
        k += 1
        # the samples in C, up to the first that needs this loop (the first is its)
        if fast is not None and k != k_python:
            k_end = n_run
            fast.set_batteries(bp)  # an event may have stopped one
            shared.update(
                delta=delta, departed=departed, next_change=next_change, left_any=left_any,
                next_event=events[0].t_s if events else math.inf,
            )  # fmt: skip
            fast.push(x, shared)
            k_stop = fast.run(k, k_end)  # where it stopped: that sample is Python's
            n_compiled += k_stop - k
            fast.pull(k_stop - k, shared)
            delta = float(shared["delta"])
            if progress is not None:
                for j in range(max(k, 0), k_stop):
                    if j % report_every == 0:
                        progress(j / n_run)
            if k_stop == n_run:
                break
            k = k_python = k_stop  # this sample in the loop below
        t = k * T_s
        for g in tripped_before:
            cause = boards[g].trips[-1].cause if boards[g].trips else "gates off"
            isolate(g, t, f"its protection tripped ({cause})")
        tripped_before = []
        for g in range(G):
            if k % ratios[g] == 0:
                rpm[g] = speeds[g](max(t, 0.0))
                u.omega[g] = machines[g].omega_r(rpm[g])
                if rpm[g] < gens[g].trip_below_rpm and u.gen_on[g]:
                    isolate(g, t, f"underspeed ({rpm[g]:.0f} rpm)")
        if k < 0:
            set_loads(first) if first_step else None
            first_step = False
        elif t + 0.5 * T_s >= next_change:  # a load's segment changes at this midpoint
            t_mid = t + 0.5 * T_s
            set_loads([
                ld.profile.segments[max(bisect.bisect_right(starts[j], t_mid) - 1, 0)][1]
                for j, ld in enumerate(grid.loads)
            ])  # fmt: skip
            later = [s for s in changes if s > t_mid]
            next_change = later[0] if later else math.inf
        while k >= 0 and events and events[0].t_s <= t + 1e-12:
            ev = events.pop(0)
            if ev.kind == "trip" and ev.target in gen_names:
                isolate(gen_names.index(ev.target), t, "tripped by event")
            elif ev.kind == "trip":
                b = bat_names.index(ev.target)
                bp[b] = replace(bp[b], i_discharge_max_A=0.0, i_charge_max_A=0.0)
            else:
                c = cable_names.index(ev.target)
                if u.cable_on[c]:
                    open_cable(c)
        if ext is not None and k == 0:
            ext.start()
        x_seen = x  # what the boards measure: the state at t, or at t + t_s
        if sampled:  # their periods first, with the duty their boards left for them
            assert ext is not None
            samples = ext.advance_sampled(x, u, seg_now, theta, T_s, t)
            x_seen = x.copy()
            for g, x_g in samples.items():
                x_seen[g], x_seen[sl["i_d"].start + g], x_seen[sl["i_q"].start + g] = x_g
        v_all = x_seen[sl["v"]]
        rec = k >= 0 and k % record_every == 0
        trip_now = []
        if coordinated:  # the whole load, measured at the loads
            rating_on = sum(gens[g].rating for g in range(G) if u.gen_on[g])
            p_share = _demand(v_all) / rating_on if rating_on else 0.0
        for g in range(G):
            if not u.gen_on[g]:
                continue
            v_dc = float(v_all[g])
            i_d, i_q = float(x_seen[sl["i_d"].start + g]), float(x_seen[sl["i_q"].start + g])
            if k < 0:
                v_pre[g, k + n_pre] = v_dc
            inside = P.v_min <= v_dc <= P.v_max
            in_band[g] = in_band[g] or inside
            if k >= 0 and lost_at[g] is None and in_band[g] and not inside:
                lost_at[g] = t
            i_out = delivered(g, x_seen)
            m = sensors[g].measure_dq((i_d, i_q), v_dc, i_out, theta[g], float(u.omega[g]))
            mb = m
            if use_offset or coordinated:  # what the board sees (tuple.__new__: fast)
                v_seen = m.v_dc + droop[g] * p_f[g] - delta if use_offset else m.v_dc
                p_load = gens[g].rating * p_share if coordinated else m.v_dc * m.i_load
                i_seen = p_load / v_seen  # the power it must deliver at the voltage it sees
                mb = _new(Measurement, (m.i_dq, v_seen, i_seen, m.theta, m.omega_r, m.i_abc))
            out = boards[g].step(mb)
            d_apply, gates = out.d_dq, out.gates_on
            if t_sample[g] > 0.0:  # this period's; the board's d_next acts over the next
                assert ext is not None
                d_apply = ext.held[g]
                d_next = boards[g].d_next  # type: ignore[attr-defined]
                # modulated at the measured angle advanced by t_s, as in sim.loop
                angle = m.theta - theta[g] if rotate[g] else 0.0
                ext.set_duty(g, _rotate(d_next, angle + float(u.omega[g]) * t_sample[g]))
            if k >= 0 and out.outer is not None:
                stats[g].append(out.outer)
            if rec:
                i_ref_now, i_dq_m = out.i_ref, m.i_dq
                n_rows[g] += 1
                rows[g][n_rows[g] - 1] = ((
                    t, v_dc, out.e_int, i_d, i_q, i_ref_now[0], i_ref_now[1], d_apply[0],
                    d_apply[1], theta[g], i_out, rpm[g], m.v_dc, i_dq_m[0], i_dq_m[1],
                    out.i_load, float(gates),
                ))  # fmt: skip
            if t_sample[g] > 0.0:  # its plant takes the held duty (grid.switching)
                assert ext is not None
                u.d_d[g], u.d_q[g] = ext.held[g]
            else:
                if rotate[g]:
                    d_apply = _rotate(d_apply, m.theta - theta[g])
                u.d_d[g], u.d_q[g] = d_apply
            p_f[g] += (m.v_dc * m.i_load - p_f[g]) * a_droop
            if not gates and t_sample[g] > 0.0:
                tripped_before.append(g)
            elif not gates:
                trip_now.append(g)
        on = v_all[u.node_on != 0] if left_any else v_all
        # (a NaN makes min and max NaN, and both comparisons false)
        if not (on.size > 0 and v_low <= on.min() and on.max() <= v_high):
            ended_early = True
            for g in range(G):
                if u.gen_on[g] and lost_at[g] is None:
                    lost_at[g] = max(t, 0.0)
            if rec:
                for g in range(G):
                    if n_rows[g] and rows[g][n_rows[g] - 1, 0] == t:
                        n_rows[g] -= 1
            break
        for g in trip_now:
            cause = boards[g].trips[-1].cause if boards[g].trips else "gates off"
            isolate(g, t, f"its protection tripped ({cause})")
        for b in range(B):  # the batteries' converters
            p = bp[b]
            e = P.v_ref - float(v_all[bat_node[b]])
            if k == -n_pre:
                z[b] = e
            z[b] += (e - z[b]) * a_hb[b]
            excess = max(abs(e) - p.support_band_V, 0.0)
            cmd = p.k_fast_A_per_V * (e - z[b]) + p.k_support_A_per_V * math.copysign(excess, e)
            soc = float(x[sl["soc"].start + b])
            high = p.i_discharge_max_A if soc > p.soc_min else 0.0
            low = -p.i_charge_max_A if soc < p.soc_max else 0.0
            u.i_cmd[b] = min(max(cmd, low), high)
        if P.restoration:
            delta += P.restoration_rate_per_s * (P.v_ref - float(v_all[pilot])) * T_s
            limit = RESTORATION_LIMIT * P.v_ref
            delta = min(max(delta, -limit), limit)
        if rec:
            r = k // record_every
            t_rec[r] = t
            grid_x[r] = x
            grid_cmd[r] = u.i_cmd
            grid_p[r] = p_f
            grid_delta[r] = delta
            grid_dep[r] = departed
            grid_on[r, :G] = u.gen_on
            grid_on[r, G:] = u.node_on
        if progress is not None and k >= 0 and k % report_every == 0:
            progress(k / n_run)
        if ext is not None:  # the switching units first, then the network (staggered)
            x = ext.advance(x, u, seg_now, theta, T_s, t)
        x = net.advance(x, u, T_s)
        for g in range(G):
            theta[g] = (theta[g] + float(u.omega[g]) * T_s) % (2.0 * math.pi)
    if progress is not None:
        progress(1.0)
    kept = int(np.sum(np.isfinite(t_rec)))
    if ext is not None:  # the switching units' flows, from their switching intervals
        ext.finish(grid_x[:kept], np.arange(kept) * record_every)
    units = []
    event_times = grid.event_times
    n_last = round(STEADY_CHECK_S / T_s)
    for g in range(G):
        data = rows[g][: n_rows[g]]
        steady = _settled(v_pre[g], buses[g], n_last) if n_pre >= n_last else None
        units.append(
            SimResult(
                data=data, outer_stats=tuple(stats[g]), T_s_inner=T_s,
                T_s_outer=boards[g].T_s_outer, duration=grid.duration,
                event_times=event_times, regulation_lost_at=lost_at[g],
                ended_early=ended_early, wall_time_s=time.perf_counter() - wall0,
                steady_start=steady, trips=boards[g].trips, record_every=record_every,
            )
        )  # fmt: skip
    return GridResult(
        grid=grid, units=tuple(units), t=t_rec[:kept], x=grid_x[:kept], i_cmd=grid_cmd[:kept],
        p_meas=grid_p[:kept], delta=grid_delta[:kept], departed=grid_dep[:kept],
        stored=net.stored_energy(grid_x[:kept], grid_on[:kept, G:], grid_on[:kept, :G]),
        left_at=tuple(left_at), ended_early=ended_early,
        wall_time_s=time.perf_counter() - wall0, network=net, compiled_samples=n_compiled,
    )  # fmt: skip


def _rotate(d: tuple[float, float], angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * d[0] - s * d[1], s * d[0] + c * d[1]
