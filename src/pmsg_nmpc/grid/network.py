"""The grid's physics: every unit, node and cable in one state, integrated with RK4.

State (SI units), in this order:

- ``v``: every node's voltage (V), the generators' DC links first;
- ``i_d``, ``i_q``: each generator's dq currents (A);
- ``i_c``: each cable's current (A), from → to;
- ``i_o``, ``soc``: each battery converter's output current into its node (A) and the
  battery's state of charge (-);
- ``v_dmp``: each node damper's capacitor voltage (V);
- the energy integrals (J): each generator's mechanical input −P_e and copper loss,
  each node's bleeder loss, each load's energy, each cable's loss, each battery's
  chemical energy (∫ v_oc i_b) and internal loss, each damper's loss. They are states
  of the same RK4 as the physics, so the balance closes to the integrator's accuracy,
  not a quadrature's.

Equations (the generator's those of ``plant.averaged``, term for term):

    L_d di_d/dt = -r_s i_d + ω L_q i_q + d_d v/2        (v its DC link)
    L_q di_q/dt = -r_s i_q - ω L_d i_d - ω λ_m + d_q v/2
    C_n dv_n/dt = i_bridge,n + Σ i_o,n - v_n/R_n - Σ i_load,n - Σ i_c,out + Σ i_c,in
                  - (v_n - v_dmp,n)/R_dmp,n;   C_dmp,n dv_dmp,n/dt = (v_n - v_dmp,n)/R_dmp,n
    L_c di_c/dt = v_from - v_to - R_c i_c
    τ di_o/dt = i_cmd - i_o;  v_n i_o = v_oc i_b - r i_b²;  Q dsoc/dt = -i_b

with i_bridge = -(3/4)(d_d i_d + d_q i_q) (the lossless averaged bridge). A unit out of
service (its breaker open) and an open cable are frozen at zero derivative; the
coupler removes them from the energy it counts.

A generator with the switching model (``external``) is integrated by its own plant
(``plant.switching``), not here: its DC link's voltage and its currents are frozen at
what the coupler writes (its plant's, at the end of the interval), its node's loads and
bleeder are its plant's, and the energy the network receives at its node, ∫ v_k
(Σ i_c,out - Σ i_c,in) dt, is the state ``e_ext_in`` (``e_ext_out``, what its plant
delivered into the cables, is the coupler's: only these two slices exist when a
generator is external; ``network.c``'s ``grid_advance_ext`` is that step, the same
operations).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pmsg_nmpc.grid.model import Grid
from pmsg_nmpc.native import kernels
from pmsg_nmpc.native.build import build_once, cache_dir, find_compiler
from pmsg_nmpc.plant.loads import ConstantCurrentLoad, ConstantPowerLoad, Load, ResistiveLoad
from pmsg_nmpc.plant.rk4 import rk4

logger = logging.getLogger("pmsg_nmpc")

SUBSTEPS = 2  # RK4 steps per 25 µs, as the averaged plant (plant/averaged.py)
SOURCE = Path(__file__).with_name("network.c")
# network.c's coupler includes the current law the boards' compiled step runs
LAW = Path(kernels.__file__).with_name("current_law.h")
_INT = ctypes.POINTER(ctypes.c_int)
_DBL = ctypes.POINTER(ctypes.c_double)
KIND_RESISTIVE, KIND_CURRENT, KIND_POWER = 0, 1, 2


def load_args(load: Load) -> tuple[int, float, float]:
    """(kind, value, knee) of a load of ``plant.loads``."""
    if isinstance(load, ConstantPowerLoad):
        return KIND_POWER, load.power, load.v_knee
    if isinstance(load, ResistiveLoad):
        return KIND_RESISTIVE, load.resistance, 1.0
    if isinstance(load, ConstantCurrentLoad):
        return KIND_CURRENT, load.current_A, 1.0
    raise TypeError(f"unknown load {load!r}")


@dataclass
class Inputs:
    """What is held over one interval: duties, speeds, which generators and cables are
    in service (1) or not (0), each load's (kind, value, knee) and each battery's
    current command. ``Network.inputs`` makes them views of two arrays the compiled
    step reads."""

    d_d: np.ndarray
    d_q: np.ndarray
    omega: np.ndarray
    gen_on: np.ndarray  # per generator: in service (breaker closed)
    node_on: np.ndarray  # per node: not disconnected with a unit
    cable_on: np.ndarray  # per cable: closed
    load_kind: np.ndarray
    load_value: np.ndarray
    load_knee: np.ndarray
    i_cmd: np.ndarray


class Network:
    """The grid's state layout, its derivative and ``advance`` over one interval."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        names = grid.node_names
        index = {n: k for k, n in enumerate(names)}
        gens = grid.generators
        self.G, self.N, self.Cc = len(gens), len(names), len(grid.cables)
        self.B, self.Lj = len(grid.batteries), len(grid.loads)
        G, N, Cc, B, Lj = self.G, self.N, self.Cc, self.B, self.Lj
        machines = [g.scenario.plant_machine for g in gens]
        buses = [g.scenario.plant_bus for g in gens]
        self.r_s = np.array([m.r_s for m in machines])
        self.L_d = np.array([m.L_d for m in machines])
        self.L_q = np.array([m.L_q for m in machines])
        self.lam = np.array([m.lambda_m for m in machines])
        self.C = np.array([b.C for b in buses] + [n.C for n in grid.nodes])
        self.R = np.array([b.R for b in buses] + [n.R for n in grid.nodes])
        self.cab_from = np.array([index[c.node_from] for c in grid.cables], dtype=int)
        self.cab_to = np.array([index[c.node_to] for c in grid.cables], dtype=int)
        self.cab_R = np.array([c.R for c in grid.cables])
        self.cab_L = np.array([c.L for c in grid.cables])
        self.load_node = np.array([index[ld.node] for ld in grid.loads], dtype=int)
        self.bat_node = np.array([index[b.node] for b in grid.batteries], dtype=int)
        bp = [b.params for b in grid.batteries]
        self.bat_tau = np.array([p.tau_s for p in bp])
        self.bat_r = np.array([p.r_int_ohm for p in bp])
        self.bat_v0 = np.array([p.v_empty_V for p in bp])
        self.bat_dv = np.array([p.v_full_V - p.v_empty_V for p in bp])
        self.bat_q = np.array([3600.0 * p.capacity_Ah for p in bp])
        damped = [(index[n.name], n) for n in grid.nodes if n.damper_C > 0]
        self.D = D = len(damped)
        self.dmp_node = np.array([k for k, _ in damped], dtype=int)
        self.dmp_R = np.array([n.damper_R for _, n in damped])
        self.dmp_C = np.array([n.damper_C for _, n in damped])
        # generators integrated by their own (switching) plant
        self.external = np.array([g.scenario.model == "switching" for g in gens], dtype=bool)
        ext = bool(self.external.any())
        # slices of the state
        k = 0
        self.sl = {}
        for name, n in (
            ("v", N), ("i_d", G), ("i_q", G), ("i_c", Cc), ("i_o", B), ("soc", B),
            ("v_dmp", D), ("e_mech", G), ("e_cu", G), ("e_bleed", N), ("e_load", Lj),
            ("e_cable", Cc), ("e_chem", B), ("e_bat", B), ("e_dmp", D),
            *((("e_ext_in", G), ("e_ext_out", G)) if ext else ()),
        ):  # fmt: skip
            self.sl[name] = slice(k, k + n)
            k += n
        self.size = k
        self.n_physical = self.sl["e_mech"].start

        self._lib = _library()
        self._idle = bool(self.external.all()) and N == G and not (Cc or B or D)
        ints = lambda a: np.ascontiguousarray(a, dtype=np.int32)  # noqa: E731
        sl = self.sl
        offsets = [sl[k].start for k in (
            "v", "i_d", "i_q", "i_c", "i_o", "soc", "v_dmp", "e_mech", "e_cu", "e_bleed",
            "e_load", "e_cable", "e_chem", "e_bat", "e_dmp",
        )]  # fmt: skip
        self._lay = ints([G, N, Cc, B, Lj, D, self.size, *offsets])
        self._idx = ints(np.concatenate([self.cab_from, self.cab_to, self.load_node,
                                         self.bat_node, self.dmp_node]))  # fmt: skip
        self._par = np.ascontiguousarray(np.concatenate([
            self.r_s, self.L_d, self.L_q, self.lam, self.C, self.R, self.cab_R, self.cab_L,
            self.bat_tau, self.bat_r, self.bat_v0, self.bat_dv, self.bat_q, self.dmp_R,
            self.dmp_C,
        ]), dtype=float)  # fmt: skip
        self._work = np.zeros(8 * self.size + 6 * N + 8)
        self._x = np.zeros(self.size)
        self._flags = np.zeros(G + N + Cc + Lj, dtype=np.int32)
        self._in = np.zeros(3 * G + 2 * Lj + B)
        ptr = lambda a, t: a.ctypes.data_as(t)  # noqa: E731
        self._args = (
            ptr(self._lay, _INT), ptr(self._idx, _INT), ptr(self._par, _DBL),
            ptr(self._flags, _INT), ptr(self._in, _DBL), ptr(self._x, _DBL),
        )  # fmt: skip
        self._work_ptr = ptr(self._work, _DBL)
        if ext:  # grid_advance_ext: the flags with the external generators held out
            self._flags_ext = np.zeros_like(self._flags)
            self._ext_on = np.zeros(G, dtype=np.int32)
            self._ext_args = (
                ptr(self._flags_ext, _INT), ptr(self._ext_on, _INT), sl["e_ext_in"].start,
                sl["e_ext_out"].start,
            )  # fmt: skip

    def inputs(self) -> Inputs:
        """The inputs of this network, views of the arrays its compiled step reads:
        every generator, node and cable in service, loads and commands zero."""
        G, N, Cc, Lj = self.G, self.N, self.Cc, self.Lj
        f, d = self._flags, self._in
        f[: G + N + Cc] = 1
        return Inputs(
            d_d=d[:G], d_q=d[G : 2 * G], omega=d[2 * G : 3 * G],
            gen_on=f[:G], node_on=f[G : G + N], cable_on=f[G + N : G + N + Cc],
            load_kind=f[G + N + Cc :], load_value=d[3 * G : 3 * G + Lj],
            load_knee=d[3 * G + Lj : 3 * G + 2 * Lj], i_cmd=d[3 * G + 2 * Lj :],
        )  # fmt: skip

    def initial_state(self) -> np.ndarray:
        x = np.zeros(self.size)
        x[self.sl["soc"]] = [b.params.soc0 for b in self.grid.batteries]
        return x

    def battery_current(self, v_node: np.ndarray, i_o: np.ndarray, soc: np.ndarray):
        """(v_oc, i_b): the open-circuit voltage and the cell current (A) that deliver
        v_node i_o through the lossless converter: v_oc i_b - r i_b² = v_node i_o."""
        v_oc = self.bat_v0 + self.bat_dv * soc
        p = v_node * i_o
        root = np.sqrt(np.maximum(v_oc * v_oc - 4.0 * self.bat_r * p, 0.0))
        return v_oc, 2.0 * p / (v_oc + root)

    def derivative(self, x: np.ndarray, u: Inputs) -> np.ndarray:
        sl, G, N = self.sl, self.G, self.N
        v = x[sl["v"]]
        i_d, i_q, i_c = x[sl["i_d"]], x[sl["i_q"]], x[sl["i_c"]]
        i_o, soc = x[sl["i_o"]], x[sl["soc"]]
        vg = v[:G]
        v_d = 0.5 * u.d_d * vg
        v_q = 0.5 * u.d_q * vg
        omega = u.omega
        di_d = (-self.r_s * i_d + omega * self.L_q * i_q + v_d) / self.L_d
        di_q = (-self.r_s * i_q - omega * self.L_d * i_d - omega * self.lam + v_q) / self.L_q
        i_bridge = -0.75 * (u.d_d * i_d + u.d_q * i_q)
        v_load = v[self.load_node]
        kind, value = u.load_kind, u.load_value
        with np.errstate(divide="ignore", invalid="ignore"):
            cpl = np.where(v_load >= u.load_knee, value / v_load, value * v_load / (u.load_knee**2))
            i_load = np.where(
                kind == KIND_POWER, cpl, np.where(kind == KIND_RESISTIVE, v_load / value, value)
            )
        i_out = np.bincount(self.load_node, weights=i_load, minlength=N)
        if self.Cc:
            i_out = i_out + np.bincount(self.cab_from, weights=i_c, minlength=N)
            i_out = i_out - np.bincount(self.cab_to, weights=i_c, minlength=N)
        i_src = np.zeros(N)
        i_src[:G] = i_bridge
        if self.B:
            i_src = i_src + np.bincount(self.bat_node, weights=i_o, minlength=N)
        if self.D:
            v_dmp = x[sl["v_dmp"]]
            i_dmp = (v[self.dmp_node] - v_dmp) / self.dmp_R
            i_out = i_out + np.bincount(self.dmp_node, weights=i_dmp, minlength=N)
        dv = (i_src - v / self.R - i_out) / self.C
        dx = np.empty(self.size)
        gen_on, node_on = u.gen_on, u.node_on
        if "e_ext_in" in sl:  # an external generator's node and machine are its plant's
            gen_on = np.where(self.external, 0, gen_on)
            node_on = node_on.copy()
            node_on[:G] = np.where(self.external, 0, node_on[:G])
            flow: np.ndarray = np.zeros(N)  # what each node delivers into its cables
            if self.Cc:  # (an open cable's current is 0)
                flow = np.bincount(self.cab_from, weights=i_c, minlength=N) - np.bincount(
                    self.cab_to, weights=i_c, minlength=N
                )
            ext_on = self.external & (u.gen_on != 0)
            dx[sl["e_ext_in"]] = np.where(ext_on, vg * flow[:G], 0.0)
            dx[sl["e_ext_out"]] = 0.0
        dx[sl["v"]] = np.where(node_on, dv, 0.0)
        dx[sl["i_d"]] = np.where(gen_on, di_d, 0.0)
        dx[sl["i_q"]] = np.where(gen_on, di_q, 0.0)
        p_e = 1.5 * omega * (self.lam * i_q + (self.L_d - self.L_q) * i_d * i_q)
        dx[sl["e_mech"]] = np.where(gen_on, -p_e, 0.0)
        dx[sl["e_cu"]] = np.where(gen_on, 1.5 * self.r_s * (i_d * i_d + i_q * i_q), 0.0)
        dx[sl["e_bleed"]] = np.where(node_on, v * v / self.R, 0.0)
        dx[sl["e_load"]] = np.where(node_on[self.load_node], v_load * i_load, 0.0)
        if self.Cc:
            di_c = (v[self.cab_from] - v[self.cab_to] - self.cab_R * i_c) / self.cab_L
            dx[sl["i_c"]] = np.where(u.cable_on, di_c, 0.0)
            dx[sl["e_cable"]] = np.where(u.cable_on, self.cab_R * i_c * i_c, 0.0)
        if self.B:
            v_oc, i_b = self.battery_current(v[self.bat_node], i_o, soc)
            on_b = u.node_on[self.bat_node]  # a battery on a node out of service stops
            dx[sl["i_o"]] = np.where(on_b, (u.i_cmd - i_o) / self.bat_tau, 0.0)
            dx[sl["soc"]] = np.where(on_b, -i_b / self.bat_q, 0.0)
            dx[sl["e_chem"]] = np.where(on_b, v_oc * i_b, 0.0)
            dx[sl["e_bat"]] = np.where(on_b, self.bat_r * i_b * i_b, 0.0)
        if self.D:
            on = u.node_on[self.dmp_node]
            dx[sl["v_dmp"]] = np.where(on, i_dmp / self.dmp_C, 0.0)
            dx[sl["e_dmp"]] = np.where(on, self.dmp_R * i_dmp * i_dmp, 0.0)
        return dx

    def advance(self, x: np.ndarray, u: Inputs, dt: float) -> np.ndarray:
        """The state after ``dt`` (s) with ``u`` held: RK4 (``plant.rk4``), ``SUBSTEPS``
        steps, the averaged plant's. With the compiled step (and ``u`` from
        ``inputs``) ``network.c`` does the same operations; this is its reference."""
        if self._idle:  # every state is a switching unit's: nothing moves here
            return x.copy()
        if self._lib is not None and u.d_d.base is self._in:
            self._x[:] = x
            if "e_ext_in" in self.sl:
                G, f = self.G, self._flags_ext
                flags_ptr, ext_ptr, o_in, o_out = self._ext_args
                f[:] = self._flags
                f[:G][self.external] = 0  # their machines ...
                f[G : 2 * G][self.external] = 0  # ... and their nodes: their plants'
                self._ext_on[:] = self.external & (self._flags[:G] != 0)
                lay, idx, par, _, inp, xs = self._args
                self._lib.grid_advance_ext(
                    lay, idx, par, flags_ptr, inp, xs, dt, SUBSTEPS, self._work_ptr, ext_ptr,
                    o_in, o_out,
                )  # fmt: skip
            else:
                self._lib.grid_advance(*self._args, dt, SUBSTEPS, self._work_ptr)
            return self._x.copy()
        return self.advance_python(x, u, dt)

    def advance_python(self, x: np.ndarray, u: Inputs, dt: float) -> np.ndarray:
        """``advance`` in Python (the reference of the compiled step)."""
        return rk4(lambda s: self.derivative(s, u), x, dt, SUBSTEPS)

    def stored_energy(self, x: np.ndarray, node_on: np.ndarray, gen_on: np.ndarray):
        """Energy (J) in the capacitors, the machines' inductances and the cables of the
        part of the grid in service; ``x`` one state or one per row (with the masks)."""
        sl = self.sl
        x = np.asarray(x)
        v, i_d = x[..., sl["v"]], x[..., sl["i_d"]]
        i_q, i_c, v_dmp = x[..., sl["i_q"]], x[..., sl["i_c"]], x[..., sl["v_dmp"]]
        node_on, gen_on = np.asarray(node_on, dtype=bool), np.asarray(gen_on, dtype=bool)
        e = np.sum(np.where(node_on, 0.5 * self.C * v * v, 0.0), axis=-1)
        w = 0.75 * (self.L_d * i_d * i_d + self.L_q * i_q * i_q)
        e = e + np.sum(np.where(gen_on, w, 0.0), axis=-1)
        dmp_on = node_on[..., self.dmp_node]
        e = e + np.sum(np.where(dmp_on, 0.5 * self.dmp_C * v_dmp**2, 0.0), axis=-1)
        return e + np.sum(0.5 * self.cab_L * i_c * i_c, axis=-1)

    def unit_energy(self, x: np.ndarray, g: int) -> float:
        """Energy (J) a generator and its DC link hold."""
        sl = self.sl
        i_d, i_q, v = x[sl["i_d"]][g], x[sl["i_q"]][g], x[sl["v"]][g]
        return float(0.5 * self.C[g] * v * v + 0.75 * (self.L_d[g] * i_d**2 + self.L_q[g] * i_q**2))

    def flows(self, x: np.ndarray) -> dict[str, float]:
        """The energy integrals (J), summed by kind."""
        return {k: float(np.sum(x[self.sl[k]])) for k in self.sl if k.startswith("e_")}


@functools.cache
def _library() -> ctypes.CDLL | None:
    """The compiled step (``network.c``), built once into the cache folder with the
    kernels' flags; None without a compiler or with ``PMSG_NMPC_COMPILED=0``."""
    if not kernels.enabled():
        return None
    compiler = find_compiler()
    if compiler is None:
        logger.warning("no C compiler: the grid's network steps run in Python")
        return None
    source = SOURCE.read_bytes() + LAW.read_bytes() + kernels.LOAD_SOURCE.read_bytes()
    key = hashlib.sha256(source + repr((compiler, kernels.CFLAGS)).encode()).hexdigest()[:32]

    def compile_in(tmp: Path) -> Path:
        so = tmp / "grid_network.so"
        subprocess.run(
            [compiler, *kernels.CFLAGS, "-I", str(LAW.parent), str(SOURCE), "-o", str(so), "-lm"],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        return so

    try:
        target = build_once(cache_dir() / f"grid_network_{key}.so", compile_in)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.CalledProcessError) as exc:
        detail = getattr(exc, "stderr", None) or exc
        logger.warning("the grid's step did not build (%s): it runs in Python", str(detail)[:500])
        return None
    lib.grid_advance.restype = None
    lib.grid_advance.argtypes = [_INT, _INT, _DBL, _INT, _DBL, _DBL, ctypes.c_double,
                                 ctypes.c_int, _DBL]  # fmt: skip
    lib.grid_advance_ext.restype = None
    lib.grid_advance_ext.argtypes = [_INT, _INT, _DBL, _INT, _DBL, _DBL, ctypes.c_double,
                                     ctypes.c_int, _DBL, _INT, *2 * [ctypes.c_int]]  # fmt: skip
    lib.grid_chunk.restype = ctypes.c_long
    lib.grid_chunk.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_long]
    return lib
