"""Generators with the switching model in a grid: each its own plant, coupled to its node.

A generator unit with ``model = "switching"`` is advanced every 25 µs by its own
``plant.switching.SwitchingPlant`` (its compiled kernel), the plant of
``pmsg-nmpc simulate --model switching``; the network (``grid.network``) holds that
generator's DC link and machine frozen (``Network.external``). The coupling is staggered,
over each interval [t, t + T]:

1. the plant advances its DC link and machine from their state at t, its DC link
   carrying the loads on its node (functions of its voltage, as in a one-generator run)
   and the current its cables take from the node at t, held;
2. its DC-link voltage at t + T is written into the network's state, which then advances
   every other node, cable and battery with that voltage held at the unit's node.

A one-generator grid (no cable) is therefore the one-generator run, operation for
operation. With cables the hold is the coupling's error: the plant delivers
I_h ∫ v_k dt into its cables, the network receives ∫ v_k(t + T) i_c dt; both are counted
(``e_ext_out``, ``e_ext_in``) and their difference is the energy balance's ``coupling``
term, reported apart. Per interval it is ≈ ½T (p(t) - p(t + T)), p = v_k i_c the power
into the cables, so over a run it telescopes to a boundary term, ½T (p(0) - p(end)).

Energy: the plant integrates its state only, so its flows (mechanical input, copper
loss, bleeder, its node's loads, what it delivers into the cables) are integrated here
from its record of every switching interval (``SwitchingPlant``'s recording: the state
at every switching instant, the switch states between), every 0.1 s of run and at its
end: from each interval's first state with the plant's own RK4 steps and stages (its
step count, ≤ T/4), the flows beside the state, every interval at once. The balance's
residual is then the plant's RK4 error on the stored energy (≈ 1e-8 of the energy
exchanged at T/4 steps, 1e-9 at T/8: tests/test_grid_switching.py). (The two-point
Hermite rule on the record's states was 2e-8 of the mechanical energy off on case 1,
whatever the plant's step: the currents' curvature from the rotating switch vector
times their steep ripple.)

Sampling inside the period (a board whose ``sample_delay`` t_s > 0: its dead-time
compensation samples t_d/2 after the carrier peak), as ``sim.loop`` does: the unit's
period k is integrated at the start of sample k (``advance_sampled``: from its state at
t, with the cable current at t, the loads of sample k and the duty its board left for
it at sample k−1, ``set_duty``), its board sees the plant's state at t + t_s
(``SwitchingPlant.sample``), and step 1 above then writes the state at t + T it already
has. The grid's state (the network's, its records and energy) stays at the periods'
starts. (A cable another unit's trip opens at sample k has then already carried its
held current into such a unit over period k: that period's energy is in ``coupling``.)

Loads a node's plant sees: one load of ``plant.loads`` (or, with cables and no load, the
held cable current) runs in the compiled kernel; several on one node, or a load beside
cables, run the plant's Python reference (the same numbers, slower).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pmsg_nmpc.grid.network import KIND_POWER, KIND_RESISTIVE, Network, load_args
from pmsg_nmpc.plant.loads import NO_LOAD, ConstantCurrentLoad, Load, ParallelLoads
from pmsg_nmpc.plant.switching import SwitchingPlant, SwitchingRecord
from pmsg_nmpc.sim.build import make_plant

_INV_SQRT3 = 1.0 / math.sqrt(3.0)


CHUNK_PERIODS = 4000  # a plant's record is integrated and dropped every 0.1 s (at 40 kHz)


class SwitchingUnits:
    """The switching generators of one run: their plants, what each period held, and
    their energy flows. A plant's record of its switching intervals is integrated and
    dropped every ``CHUNK_PERIODS`` carrier periods: the memory is that of a chunk, not
    of the run."""

    def __init__(self, net: Network) -> None:
        grid = net.grid
        self.net = net
        self.units = [g for g in range(net.G) if net.external[g]]
        self.plants: dict[int, SwitchingPlant] = {}
        for g in self.units:
            plant = make_plant(grid.generators[g].scenario)
            assert isinstance(plant, SwitchingPlant)  # the grid refuses the saturated one
            self.plants[g] = plant
        self.loads_at = {g: [j for j in range(net.Lj) if net.load_node[j] == g] for g in self.units}
        self.out_c = {g: [c for c in range(net.Cc) if net.cab_from[c] == g] for g in self.units}
        self.in_c = {g: [c for c in range(net.Cc) if net.cab_to[c] == g] for g in self.units}
        # per recorded period (from t = 0): speed, held cable current, the node's loads
        self.log: dict[int, list[tuple[float, float, tuple[tuple[int, float, float], ...]]]] = {
            g: [] for g in self.units
        }
        self.done: dict[int, list[np.ndarray]] = {g: [] for g in self.units}  # flows per chunk
        self.recording = False
        # units sampled inside the period: the duty held for the next period, the state
        # at the end of the period integrated before the sample
        self.held: dict[int, tuple[float, float]] = {}
        self.x_end: dict[int, np.ndarray] = {}

    def sample_inside(self, g: int, t_s: float, d_start: tuple[float, float]) -> None:
        """Unit ``g``'s board samples ``t_s`` (s) after the carrier peak; its first
        period is integrated with the duty ``d_start``."""
        self.plants[g].sample_delay = t_s
        self.held[g] = d_start

    def set_duty(self, g: int, d_dq: tuple[float, float]) -> None:
        """The duty a unit sampled inside the period applies over its next period."""
        self.held[g] = d_dq

    def advance_sampled(
        self, x: np.ndarray, u: Any, seg_now: list[Load | None], theta: list[float], T: float,
        t: float,
    ) -> dict[int, np.ndarray]:  # fmt: skip
        """Every unit in service sampled inside the period over [t, t + T] from ``x``
        (the grid's state at t) with its held duty; each one's (v_dc, i_d, i_q) at its
        sample instant."""
        samples = {}
        for g in self.held:
            if u.gen_on[g]:
                self.x_end[g] = self._advance(g, x, self.held[g], u, seg_now, theta, T, t)
                samples[g] = self.plants[g].sample
        return samples

    def start(self) -> None:
        """From now on (t = 0) every plant keeps its switching intervals."""
        for plant in self.plants.values():
            plant.start_recording(0.0)
        self.recording = True

    def _flush(self, g: int, t_next: float | None) -> None:
        """Integrate unit ``g``'s record so far into per-period flows and drop it; with
        ``t_next`` (s) its plant records again from then."""
        rec = self.plants[g].stop_recording()
        self.done[g].append(self._flows(g, rec))
        self.log[g] = []
        if t_next is not None:
            self.plants[g].start_recording(t_next)

    def advance(
        self,
        x: np.ndarray,
        u: Any,
        seg_now: list[Load | None],
        theta: list[float],
        T: float,
        t: float,
    ) -> np.ndarray:
        """Step 1 of the coupling: every switching unit in service over [t, t + T] from
        ``x`` (the grid's state at t, s); a copy of ``x`` with their states at t + T."""
        x = x.copy()
        sl = self.net.sl
        for g in self.units:
            if not u.gen_on[g]:
                continue
            if g in self.held:  # integrated before its sample
                new = self.x_end.pop(g)
            else:
                d = (float(u.d_d[g]), float(u.d_q[g]))
                new = self._advance(g, x, d, u, seg_now, theta, T, t)
            x[g], x[sl["i_d"].start + g], x[sl["i_q"].start + g] = new
        return x

    def _advance(
        self, g: int, x: np.ndarray, d: tuple[float, float], u: Any, seg_now: list[Load | None],
        theta: list[float], T: float, t: float,
    ) -> np.ndarray:  # fmt: skip
        """Unit ``g``'s plant over [t, t + T] from ``x`` with the duty ``d``: its state
        at t + T."""
        sl = self.net.sl
        i_c0 = sl["i_c"].start
        segs = [seg_now[j] for j in self.loads_at[g]]
        cabled = bool(self.out_c[g] or self.in_c[g])
        i_h = 0.0
        for c in self.out_c[g]:
            i_h += float(x[i_c0 + c])
        for c in self.in_c[g]:
            i_h -= float(x[i_c0 + c])
        load: Any
        if not cabled and len(segs) == 1:  # a one-generator run's load: its own object
            load = segs[0]
        elif not cabled:
            load = ParallelLoads(tuple(segs)) if segs else NO_LOAD  # type: ignore[arg-type]
        elif not segs:
            load = ConstantCurrentLoad(i_h)
        else:
            load = ParallelLoads((*segs, ConstantCurrentLoad(i_h)))  # type: ignore[arg-type]
        state = np.array([x[g], x[sl["i_d"].start + g], x[sl["i_q"].start + g]])
        omega = float(u.omega[g])
        new = self.plants[g].advance(state, d, theta[g], omega, load.current, T)
        if self.recording:
            kinds = tuple(load_args(s) for s in segs)  # type: ignore[arg-type]
            self.log[g].append((omega, i_h, kinds))
            if len(self.log[g]) == CHUNK_PERIODS:
                self._flush(g, t + T)
        return new

    def finish(self, grid_x: np.ndarray, k_rec: np.ndarray) -> None:
        """After the run: each unit's flows, integrated over its switching intervals,
        written cumulative from t = 0 into ``grid_x``'s energy slots (the recorded
        samples ``k_rec``, sample indices)."""
        if not self.recording:
            return
        sl = self.net.sl
        for g in self.units:
            if self.log[g]:
                self._flush(g, None)
            n_f = 4 + len(self.loads_at[g])
            per_period = np.vstack([np.zeros((0, n_f)), *self.done[g]])  # (periods, flows)
            cum = np.vstack([np.zeros(per_period.shape[1]), np.cumsum(per_period, axis=0)])
            at = np.minimum(k_rec, len(cum) - 1)  # after the periods before each sample
            mech, cu, bleed, out, *loads = cum[at].T
            grid_x[:, sl["e_mech"].start + g] = mech
            grid_x[:, sl["e_cu"].start + g] = cu
            grid_x[:, sl["e_bleed"].start + g] = bleed
            grid_x[:, sl["e_ext_out"].start + g] = out
            for j, e in zip(self.loads_at[g], loads, strict=True):
                grid_x[:, sl["e_load"].start + j] = e

    def _flows(self, g: int, rec: SwitchingRecord) -> np.ndarray:
        """Per carrier period: mechanical input −∫P_e, copper loss, bleeder loss, the
        energy delivered into the cables and each load's energy (J), integrated from
        each switching interval's first state with the plant's own RK4 steps (its step
        count and stages), every interval at once."""
        net = self.net
        w = rec.waveform
        log = self.log[g]
        n_p = len(log)
        n_loads = len(self.loads_at[g])
        n_f = 4 + n_loads
        if n_p == 0 or len(w.t) < 2:
            return np.zeros((0, n_f))
        t = w.t
        p = np.clip(np.searchsorted(np.asarray(rec.ripple.t), t[:-1], side="right") - 1, 0, n_p - 1)
        omega = np.array([e[0] for e in log])[p]
        i_h = np.array([e[1] for e in log])[p]
        kinds = [
            tuple(np.array([e[2][m][q] for e in log])[p] for q in range(3)) for m in range(n_loads)
        ]
        S_a, S_b, S_c = (2.0 * s[:-1] - 1.0 for s in (w.s_a, w.s_b, w.s_c))
        S_al = (2.0 * S_a - S_b - S_c) / 3.0
        S_be = (S_b - S_c) * _INV_SQRT3
        r_s, L_d, L_q, lam = (float(a[g]) for a in (net.r_s, net.L_d, net.L_q, net.lam))
        C, R = float(net.C[g]), float(net.R[g])
        span = np.diff(t)
        n_steps = np.maximum(np.ceil(span / self.plants[g].max_step - 1e-9), 1.0)
        h = span / n_steps

        def rates(v, i_d, i_q, angle):
            """The state's and the flows' time derivatives at ``angle``."""
            c, s = np.cos(angle), np.sin(angle)
            S_d = S_al * c + S_be * s
            S_q = S_be * c - S_al * s
            i_load = i_h.copy()
            p_loads = []
            for kind, value, knee in kinds:
                with np.errstate(divide="ignore", invalid="ignore"):
                    cpl = np.where(v >= knee, value / v, value * v / knee**2)
                    cur = np.where(
                        kind == KIND_POWER, cpl, np.where(kind == KIND_RESISTIVE, v / value, value)
                    )
                i_load = i_load + cur
                p_loads.append(v * cur)
            dv = (-0.75 * (S_d * i_d + S_q * i_q) - v / R - i_load) / C
            di_d = (-r_s * i_d + omega * L_q * i_q + 0.5 * v * S_d) / L_d
            di_q = (-r_s * i_q - omega * L_d * i_d - omega * lam + 0.5 * v * S_q) / L_q
            flows = [
                -1.5 * omega * (lam * i_q + (L_d - L_q) * i_d * i_q),
                1.5 * r_s * (i_d * i_d + i_q * i_q),
                v * v / R,
                i_h * v,
                *p_loads,
            ]
            return (dv, di_d, di_q), flows

        v, i_d, i_q = w.v_dc[:-1].copy(), w.i_d[:-1].copy(), w.i_q[:-1].copy()
        e = np.zeros((n_f, len(span)))
        for step in range(int(n_steps.max())):
            on = step < n_steps
            angle = w.theta[:-1] + omega * (step * h)
            k1, f1 = rates(v, i_d, i_q, angle)
            y2 = [a + 0.5 * h * k for a, k in zip((v, i_d, i_q), k1, strict=True)]
            k2, f2 = rates(y2[0], y2[1], y2[2], angle + 0.5 * omega * h)
            y3 = [a + 0.5 * h * k for a, k in zip((v, i_d, i_q), k2, strict=True)]
            k3, f3 = rates(y3[0], y3[1], y3[2], angle + 0.5 * omega * h)
            y4 = [a + h * k for a, k in zip((v, i_d, i_q), k3, strict=True)]
            k4, f4 = rates(y4[0], y4[1], y4[2], angle + omega * h)
            new = [
                a + h / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)
                for a, b1, b2, b3, b4 in zip((v, i_d, i_q), k1, k2, k3, k4, strict=True)
            ]
            v, i_d, i_q = (np.where(on, a, b) for a, b in zip(new, (v, i_d, i_q), strict=True))
            for m in range(n_f):
                de = h / 6.0 * (f1[m] + 2.0 * (f2[m] + f3[m]) + f4[m])
                e[m] += np.where(on, de, 0.0)
        out = np.zeros((n_p, n_f))
        for m in range(n_f):
            out[:, m] = np.bincount(p, weights=e[m], minlength=n_p)
        return out
