"""Regulator (Francis) equations of linear output regulation.

For a plant ``x' = A x + B u + P w`` (``x'`` is dx/dt in continuous time, x(k+1) in
discrete time), an exosystem ``w' = S w`` generating references and disturbances, the
regulated error ``e = C x + Q w`` and the control law ``u = K x + T w``, the error goes to
zero for every initial state whenever A + B K is stable (Hurwitz, or Schur in discrete
time) and (Π, T) solve

    A Π + B (K Π + T) + P = Π S
    C Π + Q = 0

(Francis 1977; eqs. outregd/outregq of the paper, which have P = 0). With constant
references S = 0 in continuous time and S = I in discrete time. The equations are linear
in (Π, U = K Π + T); they are solved here as one linear system through Kronecker
products, so the result is numerical for any dimensions, never a hand-derived constant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class RegulatorEquationsError(ValueError):
    """The regulator equations have no solution (or the data do not fit together)."""


@dataclass(frozen=True)
class RegulatorSolution:
    """A solution (Π, T) of the regulator equations.

    Parameters
    ----------
    Pi : numpy.ndarray
        Steady-state map x_ss = Π w, shape (n, q) (state units per exosystem unit).
    T : numpy.ndarray
        Feed-forward gain of u = K x + T w, shape (m, q).
    U : numpy.ndarray
        Steady-state input map u_ss = U w = K Π + T, shape (m, q).
    residual : float
        Largest absolute residual of both equations at the returned solution.
    unique : bool
        Whether the solution is unique; if not, the minimum-norm (Π, U) is returned.
    """

    Pi: np.ndarray
    T: np.ndarray
    U: np.ndarray
    residual: float
    unique: bool


def _as_matrix(name: str, value, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    m = np.atleast_2d(np.asarray(value, dtype=float))
    if m.ndim != 2 or not np.all(np.isfinite(m)):
        raise RegulatorEquationsError(f"{name} must be a finite matrix, got {value!r}")
    if (rows is not None and m.shape[0] != rows) or (cols is not None and m.shape[1] != cols):
        raise RegulatorEquationsError(
            f"{name} has shape {m.shape}; expected ({rows or '*'}, {cols or '*'})"
        )
    return m


def regulator_residual(A, B, C, Q, S, K, Pi, T, P=None) -> float:
    """Largest absolute residual of the regulator equations at (Π, T)."""
    A, B, C, Q, S, K, Pi, T = (
        np.atleast_2d(np.asarray(x, float)) for x in (A, B, C, Q, S, K, Pi, T)
    )
    P = np.zeros_like(Pi) if P is None else np.atleast_2d(np.asarray(P, float))
    r1 = A @ Pi + B @ (K @ Pi + T) + P - Pi @ S
    r2 = C @ Pi + Q
    return float(max(np.max(np.abs(r1)), np.max(np.abs(r2))))


def solve_regulator_equations(A, B, C, Q, S, K, P=None, tol: float = 1e-9) -> RegulatorSolution:
    """Solve A Π + B (K Π + T) + P = Π S, C Π + Q = 0 for (Π, T).

    Parameters
    ----------
    A, B : array_like
        Plant matrices, shapes (n, n) and (n, m).
    C, Q : array_like
        Error map e = C x + Q w, shapes (p, n) and (p, q).
    S : array_like
        Exosystem matrix, shape (q, q).
    K : array_like
        State-feedback gain of u = K x + T w, shape (m, n).
    P : array_like, optional
        Exosystem input to the plant, shape (n, q); zero when omitted (the paper's case).
    tol : float
        Largest accepted residual, relative to the size of the data.

    Raises
    ------
    RegulatorEquationsError
        When the shapes do not fit or the equations are inconsistent (no (Π, T) exists,
        e.g. a reference the plant cannot hold: a transmission zero at an eigenvalue of S).
    """
    A = _as_matrix("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise RegulatorEquationsError(f"A must be square, has shape {A.shape}")
    B = _as_matrix("B", B, rows=n)
    m = B.shape[1]
    S = _as_matrix("S", S)
    q = S.shape[0]
    if S.shape != (q, q):
        raise RegulatorEquationsError(f"S must be square, has shape {S.shape}")
    C = _as_matrix("C", C, cols=n)
    p = C.shape[0]
    Q = _as_matrix("Q", Q, rows=p, cols=q)
    K = _as_matrix("K", K, rows=m, cols=n)
    P = np.zeros((n, q)) if P is None else _as_matrix("P", P, rows=n, cols=q)

    # Unknowns z = (vec Π, vec U), column-major vec; vec(A Π) = (I ⊗ A) vec Π,
    # vec(Π S) = (Sᵀ ⊗ I) vec Π, vec(B U) = (I ⊗ B) vec U.
    eye_q = np.eye(q)
    top = np.hstack([np.kron(eye_q, A) - np.kron(S.T, np.eye(n)), np.kron(eye_q, B)])
    bottom = np.hstack([np.kron(eye_q, C), np.zeros((p * q, m * q))])
    M = np.vstack([top, bottom])
    rhs = -np.concatenate([P.flatten(order="F"), Q.flatten(order="F")])
    z, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    unique = int(np.linalg.matrix_rank(M)) == M.shape[1]
    Pi = z[: n * q].reshape((n, q), order="F")
    U = z[n * q :].reshape((m, q), order="F")
    T = U - K @ Pi
    residual = regulator_residual(A, B, C, Q, S, K, Pi, T, P)
    scale = 1.0 + max(np.max(np.abs(M)), np.max(np.abs(rhs)), 0.0)
    if not residual <= tol * scale:
        raise RegulatorEquationsError(
            f"the regulator equations have no solution (least-squares residual {residual:.3g}): "
            "the plant cannot hold the exosystem's steady state, typically because it has a "
            "transmission zero at an eigenvalue of S (e.g. no DC gain for a constant reference)"
        )
    return RegulatorSolution(Pi=Pi, T=T, U=U, residual=residual, unique=unique)
