"""Compiled per-sample kernels: the averaged plant's RK4 step and the current controller.

The readable reference of each kernel is the Python implementation it mirrors
(``plant.averaged.AveragedPlant.advance`` with ``plant.machine.current_derivative`` and
``plant.bus``, ``control.current_loop.controller.CurrentController.step``); the kernels
do the same arithmetic on plain floats, compiled by numba (``cache=True``: compiled
once per machine into numba's on-disk cache next to this file, or ``$NUMBA_CACHE_DIR``).
tests/test_kernels.py runs closed loops both ways and compares the trajectories.

``enabled()`` says whether the plant and the controller use them: yes unless the
environment sets ``PMSG_NMPC_COMPILED=0`` (then, and wherever a kernel does not apply,
e.g. a load type of your own, the Python implementation runs).

Cost (the project's 2-core VM): importing numba ≈ 0.2 s CPU per process; a kernel's
first call in a fresh cache compiles it (≈ 2 s for both); later processes load them from
the cache (≈ 20 ms).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np

# Load kinds of ``averaged_advance``: i_L = v/R, a constant current, P/v (resistive
# below the knee), as in ``plant.loads``.
LOAD_RESISTIVE, LOAD_CURRENT, LOAD_POWER = 0, 1, 2


def enabled() -> bool:
    """True unless ``PMSG_NMPC_COMPILED=0``: use the compiled kernels."""
    return os.environ.get("PMSG_NMPC_COMPILED", "1") != "0"


@numba.njit(cache=True)
def _load_current(kind: int, value: float, v_knee: float, v_dc: float) -> float:
    if kind == LOAD_RESISTIVE:
        return v_dc / value
    if kind == LOAD_CURRENT:
        return value
    if v_dc >= v_knee:
        return value / v_dc
    return value * v_dc / v_knee**2


@numba.njit(cache=True)
def _derivative(v, i_d, i_q, d_d, d_q, omega, i_load, r_s, L_d, L_q, lam, R, C):
    v_d = 0.5 * d_d * v
    v_q = 0.5 * d_q * v
    di_d = (-r_s * i_d + omega * L_q * i_q + v_d) / L_d
    di_q = (-r_s * i_q - omega * L_d * i_d - omega * lam + v_q) / L_q
    i_bridge = -0.75 * (d_d * i_d + d_q * i_q)
    dv = (i_bridge - v / R - i_load) / C
    return dv, di_d, di_q


@numba.njit(cache=True)
def averaged_advance(
    v: float,
    i_d: float,
    i_q: float,
    d_d: float,
    d_q: float,
    omega: float,
    load_kind: int,
    load_value: float,
    v_knee: float,
    plant: np.ndarray,
    dt: float,
    substeps: int,
) -> tuple[float, float, float]:
    """(v_dc, i_d, i_q) after dt (s) of the averaged plant with the duties held: RK4 on
    ``substeps`` steps; ``plant`` = (r_s, L_d, L_q, λ_m, R, C) in SI units."""
    r_s, L_d, L_q, lam, R, C = plant[0], plant[1], plant[2], plant[3], plant[4], plant[5]
    h = dt / substeps
    for _ in range(substeps):
        il = _load_current(load_kind, load_value, v_knee, v)
        a0, a1, a2 = _derivative(v, i_d, i_q, d_d, d_q, omega, il, r_s, L_d, L_q, lam, R, C)
        v1, d1, q1 = v + 0.5 * h * a0, i_d + 0.5 * h * a1, i_q + 0.5 * h * a2
        il = _load_current(load_kind, load_value, v_knee, v1)
        b0, b1, b2 = _derivative(v1, d1, q1, d_d, d_q, omega, il, r_s, L_d, L_q, lam, R, C)
        v2, d2, q2 = v + 0.5 * h * b0, i_d + 0.5 * h * b1, i_q + 0.5 * h * b2
        il = _load_current(load_kind, load_value, v_knee, v2)
        c0, c1, c2 = _derivative(v2, d2, q2, d_d, d_q, omega, il, r_s, L_d, L_q, lam, R, C)
        v3, d3, q3 = v + h * c0, i_d + h * c1, i_q + h * c2
        il = _load_current(load_kind, load_value, v_knee, v3)
        e0, e1, e2 = _derivative(v3, d3, q3, d_d, d_q, omega, il, r_s, L_d, L_q, lam, R, C)
        v = v + h / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + e0)
        i_d = i_d + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + e1)
        i_q = i_q + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + e2)
    return v, i_d, i_q


# Layout of the current controller's arrays (``CurrentController``):
# gains: d_max, delay, then per axis j = 0 (d), 1 (q): a, b, hold, l_i, l_delta, T, k_i, k_u
#   at 2 + 8 j ...; then the per-speed model at MODEL: Φ (4, row-major), Γ (4), e (2),
#   D_u (4), D_x (4), v_0 (2).
# state: prior (2), delta (2), d_applied (2).
GAIN_AXIS = 2
MODEL = 18
N_GAINS = MODEL + 20


@numba.njit(cache=True)
def current_step(
    g: np.ndarray,
    s: np.ndarray,
    y0: float,
    y1: float,
    v_dc: float,
    ref0: float,
    ref1: float,
) -> tuple[float, float, bool]:
    """One ``CurrentController.step`` on the arrays ``g`` (gains and model, read) and
    ``s`` (state, updated): (d_d, d_q, saturated)."""
    d_max, delay = g[0], g[1]
    a0, b0, hold0, li0, ld0, T0, ki0, ku0 = g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9]
    a1, b1, hold1, li1 = g[10], g[11], g[12], g[13]
    ld1, T1, ki1, ku1 = g[14], g[15], g[16], g[17]
    m = MODEL
    P00, P01, P10, P11 = g[m], g[m + 1], g[m + 2], g[m + 3]
    G00, G01, G10, G11 = g[m + 4], g[m + 5], g[m + 6], g[m + 7]
    e0, e1 = g[m + 8], g[m + 9]
    U00, U01, U10, U11 = g[m + 10], g[m + 11], g[m + 12], g[m + 13]
    X00, X01, X10, X11 = g[m + 14], g[m + 15], g[m + 16], g[m + 17]
    w00, w01 = g[m + 18], g[m + 19]
    half_vdc = 0.5 * max(v_dc, 1.0)

    inn0, inn1 = y0 - s[0], y1 - s[1]
    xf0, xf1 = s[0] + li0 * inn0, s[1] + li1 * inn1
    dl0, dl1 = s[2] + ld0 * inn0, s[3] + ld1 * inn1

    if delay != 0.0:
        w0 = s[4] * half_vdc + e0
        w1 = s[5] * half_vdc + e1
        p0 = P00 * xf0 + P01 * xf1 + G00 * w0 + G01 * w1 + dl0
        p1 = P10 * xf0 + P11 * xf1 + G10 * w0 + G11 * w1 + dl1
        up0 = (p0 - a0 * xf0) / b0
        up1 = (p1 - a1 * xf1) / b1
        ue0 = ki0 * xf0 + ku0 * up0 + T0 * ref0
        ue1 = ki1 * xf1 + ku1 * up1 + T1 * ref1
    else:
        p0, p1 = xf0, xf1
        ue0 = ki0 * xf0 + T0 * ref0
        ue1 = ki1 * xf1 + T1 * ref1
    uc0 = ue0 - dl0 / b0
    uc1 = ue1 - dl1 / b1
    uh0 = hold0 * p0 - dl0 / b0
    uh1 = hold1 * p1 - dl1 / b1

    du0, du1 = uc0 - uh0, uc1 - uh1
    h0 = U00 * uh0 + U01 * uh1 + X00 * p0
    h0 += X01 * p1 + w00
    h1 = U10 * uh0 + U11 * uh1 + X10 * p0
    h1 += X11 * p1 + w01
    g0 = U00 * du0 + U01 * du1
    g1 = U10 * du0 + U11 * du1
    v_limit = d_max * half_vdc
    # The largest α in [0, 1] with |h + α g| ≤ v_limit (0 if h is on or outside it).
    hh = h0 * h0 + h1 * h1
    r2 = v_limit * v_limit
    end0, end1 = h0 + g0, h1 + g1
    if hh >= r2:
        alpha = 0.0
    elif end0 * end0 + end1 * end1 <= r2:
        alpha = 1.0
    else:
        gg = g0 * g0 + g1 * g1
        hg = h0 * g0 + h1 * g1
        alpha = (-hg + math.sqrt(hg * hg + gg * (r2 - hh))) / gg
    saturated = alpha < 1.0
    if alpha > 0.0:
        vd = h0 + alpha * g0
        vq = h1 + alpha * g1
    else:
        vd = h0 + g0
        vq = h1 + g1
        magnitude = math.hypot(vd, vq)
        saturated = magnitude > v_limit
        if saturated:
            vd *= v_limit / magnitude
            vq *= v_limit / magnitude
    d_d = vd / half_vdc
    d_q = vq / half_vdc

    s[2], s[3] = dl0, dl1
    s[4], s[5] = d_d, d_q
    if delay != 0.0:
        s[0], s[1] = p0, p1
    else:
        w0 = d_d * half_vdc + e0
        w1 = d_q * half_vdc + e1
        s[0] = P00 * xf0 + P01 * xf1 + G00 * w0 + G01 * w1 + dl0
        s[1] = P10 * xf0 + P11 * xf1 + G10 * w0 + G11 * w1 + dl1
    return d_d, d_q, saturated
