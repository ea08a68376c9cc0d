"""State-feedback gains by semidefinite programming: a pole region (disk) with a gain bound.

The eigenvalues of A + B K lie in the open disk of centre c and radius r if and only if
there is a P ≻ 0 with (A + B K - c I) P (A + B K - c I)ᵀ ≺ r² P (Chilali & Gahinet 1996).
With Y = K P and a Schur complement this is the LMI

    [[ r P,  A P + B Y - c P ],
     [ (·)ᵀ,  r P            ]] ≻ 0,

and K P Kᵀ ⪯ γ I, written [[γ I, Y], [Yᵀ, P]] ⪰ 0, bounds ‖K‖₂ ≤ √γ once P ⪰ I (P is
free up to a scale, which P ⪰ I fixes). Minimising γ gives the smallest gain, hence the
least noise amplification and voltage demand, that still puts every pole in the disk.
X = P⁻¹ is the Lyapunov certificate: (A_cl - c I)ᵀ X (A_cl - c I) ≺ r² X, so
V(x) = xᵀ X x decays by at least r² per sample about the centre.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np


class GainSynthesisError(RuntimeError):
    """No gain meets the pole region and the gain bound (or every solver failed)."""


@dataclass(frozen=True)
class DiskPlacement:
    """Result of the disk pole-region synthesis.

    Parameters
    ----------
    K : numpy.ndarray
        State-feedback gain (m, n) of u = K x.
    P : numpy.ndarray
        LMI variable (n, n), P ⪰ I; K = Y P⁻¹.
    lyapunov_matrix : numpy.ndarray
        X = P⁻¹: (A_cl - c I)ᵀ X (A_cl - c I) ≺ r² X.
    closed_loop_poles : numpy.ndarray
        Eigenvalues of A + B K (complex).
    spectral_radius : float
        Largest pole modulus.
    gain_norm : float
        ‖K‖₂ of the returned gain.
    center, radius : float
        The disk asked for.
    solver : str
        The solver that produced the gain.
    """

    K: np.ndarray
    P: np.ndarray
    lyapunov_matrix: np.ndarray
    closed_loop_poles: np.ndarray
    spectral_radius: float
    gain_norm: float
    center: float
    radius: float
    solver: str


def certificate_margin(A, B, K, X, center: float, radius: float) -> float:
    """Smallest eigenvalue of r² X - (A_cl - c I)ᵀ X (A_cl - c I); > 0 certifies the disk."""
    A_cl = np.asarray(A, float) + np.asarray(B, float) @ np.asarray(K, float)
    M = A_cl - center * np.eye(A_cl.shape[0])
    G = radius**2 * X - M.T @ X @ M
    return float(np.min(np.linalg.eigvalsh(0.5 * (G + G.T))))


def disk_pole_placement(
    A,
    B,
    center: float,
    radius: float,
    gain_bound: float,
    solvers: tuple[str, ...] = ("CLARABEL", "SCS"),
    margin: float = 1e-3,
) -> DiskPlacement:
    """Smallest-norm K with eig(A + B K) in the disk |z - center| < radius and ‖K‖₂ ≤ gain_bound.

    Parameters
    ----------
    A, B : array_like
        Discrete-time plant x(k+1) = A x(k) + B u(k), shapes (n, n), (n, m).
    center, radius : float
        Pole region (dimensionless, z-plane); the disk must lie in the unit disk.
    gain_bound : float
        Upper bound on ‖K‖₂ (units of u per unit of x).
    solvers : tuple of str
        cvxpy solvers tried in order (Clarabel, then SCS as fallback).
    margin : float
        Relative shrink of the radius inside the LMI, so that the certificate holds
        strictly for the requested radius despite solver tolerances.

    Raises
    ------
    GainSynthesisError
        When the LMIs are infeasible (region too small for the gain bound) or no solver
        returns a gain whose poles and certificate check out.
    """
    import cvxpy as cp  # design time only; the controller never imports cvxpy

    A = np.atleast_2d(np.asarray(A, float))
    B = np.atleast_2d(np.asarray(B, float))
    n, m = B.shape
    if not (radius > 0 and abs(center) + radius <= 1.0 + 1e-12):
        raise GainSynthesisError(
            f"disk (center {center}, radius {radius}) must be a non-empty disk inside the unit disk"
        )
    if not gain_bound > 0:
        raise GainSynthesisError(f"gain_bound = {gain_bound}: must be positive")

    r_lmi = radius * (1.0 - margin)
    P = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    gamma = cp.Variable()
    M = A @ P + B @ Y - center * P
    constraints = [
        cp.bmat([[r_lmi * P, M], [M.T, r_lmi * P]]) >> 0,
        P >> np.eye(n),
        cp.bmat([[gamma * np.eye(m), Y], [Y.T, P]]) >> 0,
        gamma <= gain_bound**2,
    ]
    problem = cp.Problem(cp.Minimize(gamma), constraints)
    failures = []
    for solver in solvers:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "inaccurate" is judged by the checks below
                problem.solve(solver=solver)
        except cp.error.SolverError as exc:
            failures.append(f"{solver}: {exc}")
            continue
        if problem.status in ("infeasible", "infeasible_inaccurate"):
            raise GainSynthesisError(
                f"no gain with ‖K‖ ≤ {gain_bound} puts the poles in the disk |z - {center}| < "
                f"{radius} ({solver}: {problem.status}); enlarge the disk or the gain bound"
            )
        if P.value is None or Y.value is None:
            failures.append(f"{solver}: {problem.status}")
            continue
        P_val = 0.5 * (P.value + P.value.T)
        K = Y.value @ np.linalg.inv(P_val)
        poles = np.linalg.eigvals(A + B @ K)
        X = np.linalg.inv(P_val)
        ok = (
            np.max(np.abs(poles - center)) < radius
            and np.linalg.norm(K, 2) <= gain_bound * (1 + 1e-6)
            and certificate_margin(A, B, K, X, center, radius) > 0
        )
        if not ok:
            failures.append(f"{solver}: {problem.status}, solution fails the checks")
            continue
        return DiskPlacement(
            K=K,
            P=P_val,
            lyapunov_matrix=X,
            closed_loop_poles=poles,
            spectral_radius=float(np.max(np.abs(poles))),
            gain_norm=float(np.linalg.norm(K, 2)),
            center=float(center),
            radius=float(radius),
            solver=solver,
        )
    raise GainSynthesisError("disk pole placement failed: " + "; ".join(failures))
