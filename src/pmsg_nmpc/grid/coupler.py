"""The coupler's samples in C (``network.c``'s ``grid_chunk``).

``simulate_grid`` runs its samples in C, with two Python callbacks at each outer sample:
the speed profiles' samples and the outer controllers' steps (the NMPC or a baseline,
unchanged). It takes a sample back into its Python loop where something happens there
(a load change, an event, an underspeed or protection trip, a node leaving its band, the
run's end). The C does the Python loop's operations in the same order (compiled with
``-ffp-contract=off``), so a run is the same numbers with or without it
(``tests/test_grid_compiled.py``: bit for bit on the shipped grids).

``CompiledSamples`` holds the C structs: ``push`` copies the Python objects' state in
(the boards, their protections and sensor filters, the coupler's droop, restoration,
batteries' filters and angles), ``run`` advances, ``pull`` copies it back. A grid
qualifies when every board is the Python ``DriveController`` with a measured load
(no load observer, no feed-forward, no learnt voltage scale), its current loop the
compiled one, and its sensors have ideal phase currents and angle and no noise
(``eligible``); otherwise the whole run is the Python loop.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from pmsg_nmpc.control.board import DriveController
from pmsg_nmpc.control.current_loop.controller import CurrentController
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.frames import _SQRT3_2
from pmsg_nmpc.grid.model import BatteryParams
from pmsg_nmpc.plant.sensors import Sensors

_d, _i, _p = ctypes.c_double, ctypes.c_int, ctypes.c_void_p
_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_long)
MAX_GENERATORS = 64  # grid_chunk's scratch arrays


class _Chan(ctypes.Structure):
    _fields_ = [
        *((n, _i) for n in ("on", "filtered", "clip", "quantised")),
        *((n, _d) for n in ("gain", "offset", "a", "b_prev", "b_now", "lo", "hi", "lsb",
                            "code_max")),
    ]  # fmt: skip


class _Gen(ctypes.Structure):
    _fields_ = [
        ("ch", _Chan * 3),
        ("prot_enabled", _i), ("delay", _i),
        *((n, _d) for n in ("prot_alpha", "i_max", "v_high", "v_low", "v_arm", "T_s", "droop",
                            "rating", "omega_cached", "compensates", "rpm")),
        ("law", _p), ("law_state", _p), ("rows", _p), ("v_pre", _p),
        *((n, _i) for n in ("uv_armed", "in_band", "lost", "n_rows")),
        ("theta", _d), ("omega", _d), ("i_ref", _d * 2), ("d_pending", _d * 2),
        ("d_before", _d * 2), ("e_int", _d), ("i_filt", _d), ("ch_y", _d * 3), ("ch_u", _d * 3),
    ]  # fmt: skip


class _Coupler(ctypes.Structure):
    _fields_ = [
        *((n, _i) for n in ("G", "N", "Cc", "B", "Lj", "n_pre", "record_every", "use_offset",
                            "coordinated", "restoration", "left_any", "pilot", "substeps",
                            "size", "error", "speed_varying")),
        *((n, _d) for n in ("T_s", "v_ref", "v_min", "v_max", "v_low", "v_high", "a_droop",
                            "rate", "limit", "delta", "departed", "next_change", "next_event",
                            "sqrt3_2", "tau")),
        *((n, _p) for n in ("lay", "idx", "par", "flags", "in_", "x", "work", "gen", "z",
                            "a_hb", "bp", "p_f", "bleed_R", "t_rec", "rec_x", "rec_cmd",
                            "rec_p", "rec_delta", "rec_dep", "rec_on")),
        ("speed", _CALLBACK), ("outer", _CALLBACK),
        *((n, _p) for n in ("ratio", "out_on", "out_v", "out_i", "out_om", "ret_iref",
                            "ret_eint")),
    ]  # fmt: skip


def _check_layout(lib: Any) -> None:
    """RuntimeError unless the ctypes mirror is the C's layout (``grid_coupler_layout``)."""
    out = (ctypes.c_long * 4)()
    lib.grid_coupler_layout(out)
    mirror = (ctypes.sizeof(_Coupler), _Coupler.ret_eint.offset, ctypes.sizeof(_Gen),
              _Gen.ch_u.offset)  # fmt: skip
    if tuple(out) != mirror:
        raise RuntimeError(f"grid/coupler.py's structs {mirror} are not network.c's {tuple(out)}")


def _address(a: np.ndarray) -> int:
    assert a.flags.c_contiguous
    return a.ctypes.data


def _loop(board: DriveController) -> CurrentController:
    """The board's current loop (``eligible`` checked it is the compiled one)."""
    return cast(CurrentController, board.current_loop)


def eligible(boards: list[Any], sensors: list[Sensors], lib: Any) -> bool:
    """Whether ``grid_chunk`` can step these boards and sensors (see the module)."""
    if lib is None or len(boards) > MAX_GENERATORS:
        return False
    for board, s in zip(boards, sensors, strict=True):
        if type(board) is not DriveController:
            return False
        if board.load_observer or board.load_feedforward or board.voltage_scale:
            return False
        loop = board.current_loop
        if type(loop) is not CurrentController or loop._step_c is None:
            return False
        p = s.params
        if not (all(c.is_ideal for c in p.phases) and p.angle.is_ideal):
            return False
        if any(c.noise_std > 0 for c in (p.v_dc, p.load_current, p.speed)):
            return False
    return True


class CompiledSamples:
    """The C coupler of one run (see the module): built once, ``push``/``run``/``pull``
    around each stretch of inner samples."""

    def __init__(self, net: Any, boards: list[DriveController], sensors: list[Sensors],
                 arrays: dict[str, Any], settings: dict[str, Any],
                 speed: Callable[[int], bool], stats: list[list[OuterStats]]) -> None:  # fmt: skip
        """``speed(k)``: sample every generator's speed at sample ``k`` (an outer sample
        of one at least) as the Python loop does; True where one trips on underspeed.
        ``stats``: each generator's outer steps' stats, appended to."""
        self.lib, self.net = net._lib, net
        _check_layout(self.lib)
        self.boards, self.sensors = boards, sensors
        G = net.G
        self._speed, self._stats = speed, stats
        self.failure: BaseException | None = None
        n = max(G, 1)
        arrays = arrays | {
            "ratio": np.array([b.ratio for b in boards] or [1], dtype=np.int32),
            "out_on": np.zeros(n, dtype=np.int32), "out_v": np.zeros(n), "out_i": np.zeros(n),
            "out_om": np.zeros(n), "ret_iref": np.zeros(2 * n), "ret_eint": np.zeros(n),
        }  # fmt: skip
        self.gens = (_Gen * max(G, 1))()
        c = self.c = _Coupler()
        for name in ("G", "N", "Cc", "B", "Lj", "size"):
            setattr(c, name, getattr(net, name))
        for name, value in settings.items():
            setattr(c, name, value)
        c.sqrt3_2, c.tau = _SQRT3_2, 2.0 * math.pi
        self._keep = arrays  # the arrays the C writes, kept alive with their addresses
        for name in ("z", "a_hb", "bp", "p_f", "bleed_R", "t_rec", "rec_x", "rec_cmd", "rec_p",
                     "rec_delta", "rec_dep", "rec_on", "ratio", "out_on", "out_v", "out_i",
                     "out_om", "ret_iref", "ret_eint"):  # fmt: skip
            setattr(c, name, _address(arrays[name]))
        # the callbacks, kept alive with the struct that points at them
        self._callbacks = (_CALLBACK(self._speed_sample), _CALLBACK(self._outer_steps))
        c.speed, c.outer = self._callbacks
        c.lay, c.idx, c.par = _address(net._lay), _address(net._idx), _address(net._par)
        c.flags, c.in_ = _address(net._flags), _address(net._in)
        c.work = _address(net._work)
        c.gen = ctypes.addressof(self.gens)
        self._channels = []
        for g, (board, s) in enumerate(zip(boards, sensors, strict=True)):
            u = self.gens[g]
            chans = (s._v_dc, s._i_load, s._speed)
            self._channels.append(chans)
            for j, ch in enumerate(chans):
                if ch is None:
                    continue
                cc = u.ch[j]
                cc.on, cc.filtered, cc.clip = 1, int(ch.filtered), int(ch.clip)
                cc.quantised = int(bool(ch.lsb))
                cc.gain, cc.offset, cc.a = ch.gain, ch.offset, ch.a
                cc.b_prev, cc.b_now, cc.lo, cc.hi = ch.b_prev, ch.b_now, ch.lo, ch.hi
                cc.lsb, cc.code_max = float(ch.lsb or 0.0), float(ch.code_max)
            prot, loop = board.protection, _loop(board)
            u.prot_enabled, u.delay = int(prot._enabled), int(board.delay)
            u.prot_alpha, u.i_max, u.v_high = prot._alpha, prot.i_max, prot.v_high
            u.v_low, u.v_arm, u.T_s = prot.v_low, prot.v_arm, board.T_s
            u.compensates = float(loop.compensates)
            u.law, u.law_state = ctypes.addressof(loop._law), ctypes.addressof(loop._state)
            u.rows = _address(arrays["rows"][g])
            u.v_pre = _address(arrays["v_pre"][g])

    def set_batteries(self, params: list[BatteryParams]) -> None:
        """The batteries' law parameters (an event may have changed them)."""
        self._keep["bp"][:] = [
            v for p in params for v in (
                p.k_fast_A_per_V, p.k_support_A_per_V, p.support_band_V, p.soc_min,
                p.soc_max, p.i_discharge_max_A, p.i_charge_max_A,
            )
        ]  # fmt: skip

    def push(self, x: np.ndarray, state: dict[str, Any]) -> None:
        """The Python objects' state into the C structs (``x``: the network's state,
        advanced in place)."""
        c = self.c
        c.x = _address(x)
        self._rpm = state["rpm"]  # the speed callback's samples
        for name in ("delta", "departed", "next_change", "next_event", "left_any"):
            setattr(c, name, state[name])
        theta, rpm = state["theta"], state["rpm"]
        in_band, lost_at, n_rows = state["in_band"], state["lost_at"], state["n_rows"]
        droop, rating = state["droop"], state["rating"]
        for g, board in enumerate(self.boards):
            u = self.gens[g]
            prot = board.protection
            u.theta, u.rpm, u.droop, u.rating = theta[g], rpm[g], droop[g], rating[g]
            u.in_band, u.lost, u.n_rows = in_band[g], lost_at[g] is not None, n_rows[g]
            u.omega, u.e_int, u.i_filt = board._omega, board._e_int, prot._i_filtered
            u.i_ref[0], u.i_ref[1] = board._i_ref
            u.d_pending[0], u.d_pending[1] = board._d_pending
            u.d_before[0], u.d_before[1] = board._d_before
            u.uv_armed = prot._uv_armed
            cached = _loop(board)._omega_cached
            u.omega_cached = math.nan if cached is None else cached
            for j, ch in enumerate(self._channels[g]):
                if ch is not None:
                    u.ch_y[j], u.ch_u[j] = ch.y, ch.u_prev

    def _speed_sample(self, k: int) -> int:
        try:
            tripped = self._speed(k)
            for g, rpm in enumerate(self._rpm):
                self.gens[g].rpm = rpm
            return 1 if tripped else 0
        except BaseException as exc:  # raised again by run, not lost in the C
            self.failure = exc
            return -1

    def _outer_steps(self, k: int) -> int:
        """Every board's outer step whose outer sample ``k`` is (``DriveController.step``:
        the outer controller with the measured DC-link voltage, load and held speed,
        then the current loop's model at that speed, as ``CurrentController.step``)."""
        try:
            keep = self._keep
            on, v, i, om = keep["out_on"], keep["out_v"], keep["out_i"], keep["out_om"]
            iref, eint = keep["ret_iref"], keep["ret_eint"]
            for g, board in enumerate(self.boards):
                if not on[g]:
                    continue
                omega = float(om[g])
                i_d, i_q, stats = board.outer.step(float(v[g]), float(i[g]), omega)
                iref[2 * g], iref[2 * g + 1], eint[g] = i_d, i_q, stats.e_int
                if k >= 0:
                    self._stats[g].append(stats)
                loop = _loop(board)
                if omega != loop._omega_cached:
                    loop._model(omega)
                self.gens[g].omega_cached = omega
            return 0
        except BaseException as exc:
            self.failure = exc
            return -1

    def run(self, k0: int, k1: int) -> int:
        """Samples ``k0`` up to ``k1`` (excluded); the sample it stopped at."""
        self.c.error = 0
        k = int(self.lib.grid_chunk(ctypes.addressof(self.c), k0, k1))
        if self.c.error:
            failure, self.failure = self.failure, None
            raise failure if failure is not None else RuntimeError("the grid's C step failed")
        return k

    def pull(self, done: int, state: dict[str, Any]) -> None:
        """The C structs' state back into the Python objects after ``done`` samples."""
        c = self.c
        state["delta"] = c.delta
        theta, in_band, n_rows = state["theta"], state["in_band"], state["n_rows"]
        gen_on = self.net._flags
        for g, board in enumerate(self.boards):
            u = self.gens[g]
            theta[g] = u.theta  # every generator's angle turns, in service or not
            if not gen_on[g]:
                continue
            in_band[g], n_rows[g] = bool(u.in_band), u.n_rows
            board._k += done
            board._d_pending = (u.d_pending[0], u.d_pending[1])
            board._omega, board._e_int = u.omega, u.e_int
            board._i_ref = (u.i_ref[0], u.i_ref[1])
            board._d_before = (u.d_before[0], u.d_before[1])
            prot = board.protection
            prot._i_filtered, prot._uv_armed = u.i_filt, bool(u.uv_armed)
            loop = _loop(board)
            loop.saturated = loop._state.saturated != 0
            for j, ch in enumerate(self._channels[g]):
                if ch is not None:
                    ch.y, ch.u_prev = u.ch_y[j], u.ch_u[j]
