"""A saturated machine's magnetics from a flux map: ψ_d(i_d, i_q), ψ_q(i_d, i_q) on a grid.

A flux map is what a finite-element tool (JMAG, Motor-CAD, FEMM) gives of a machine:
the flux linkages at the currents of a rectangular (i_d, i_q) grid, in the rotor frame,
motor convention, peak values of the amplitude-invariant dq transform (docs/model.md),
so ψ_d(0, 0) is the magnets' flux linkage λ_m. Two file layouts (docs/saturation.md):

- CSV: a header row naming the columns ``i_d_A``, ``i_q_A``, ``psi_d_Vs``, ``psi_q_Vs``
  (in any order; other columns are ignored), one row per grid point, rows in any order;
  every i_d value of the grid with every i_q value exactly once. Lines starting with
  ``#`` are comments.
- MAT (MATLAB ``save``, format v7 or earlier): vectors ``i_d_A`` (n_d) and ``i_q_A``
  (n_q), increasing, and matrices ``psi_d_Vs`` and ``psi_q_Vs`` of n_d rows and n_q
  columns: element (k, j) at (i_d_A(k), i_q_A(j)), the order of ``ndgrid`` and of a
  Simulink 2-D lookup table (``meshgrid`` gives the transpose).

The map is interpolated by bicubic splines (scipy's ``RectBivariateSpline``, through
every point), so the incremental inductances ∂ψ/∂i are continuous. The currents of a
flux come from an inverse map, solved once by Newton's method on the splines at the
nodes of a flux grid and splined in turn (``FluxMap.inverse_map``; within 4e-6 A of
Newton on the shipped map at a twelfth of its time, benchmarks/flux_map.py), and by
Newton beyond that grid's fluxes. Beyond the grid the map
continues with the value and incremental inductances of its nearest edge point (first
order): the grid must cover the current circle |i| ≤ I_peak, and a transient beyond it
(until the protection trips) sees the edge's inductances.

Checked when a map is read: the layout, finite numbers, a rectangular grid, a map that
is invertible (its incremental inductance matrix positive definite at every grid point
and between them: then ψ(i) is one-to-one), and its physical consistency, the largest
|∂ψ_d/∂i_q − ∂ψ_q/∂i_d| over the grid against its cross terms (a map from one magnetic
energy has them equal): a note below ``RECIPROCITY_WARNING`` of them, a warning above
it, an error above ``RECIPROCITY_ERROR``.
"""

from __future__ import annotations

import csv
import hashlib
import logging
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.interpolate import RectBivariateSpline

from pmsg_nmpc.params import ParameterError

if TYPE_CHECKING:
    from pmsg_nmpc.plant.saturation import SaturationParams

logger = logging.getLogger("pmsg_nmpc")

COLUMNS = ("i_d_A", "i_q_A", "psi_d_Vs", "psi_q_Vs")
MIN_POINTS = 4  # per axis: a cubic spline needs four
# |∂ψ_d/∂i_q − ∂ψ_q/∂i_d| as a share of the map's cross terms (their largest magnitude
# over the grid, at least 1 % of its smallest self inductance, so a map without cross
# coupling is not judged by its rounding): a FEM map is reciprocal to its mesh's
# accuracy, a few per cent; beyond half of the cross terms the columns are mixed up (an
# axis or a sign), not a machine.
RECIPROCITY_WARNING = 0.05
RECIPROCITY_ERROR = 0.5
NEWTON_TOL_A = 1e-9
# Points per axis of the inverse map's flux grid (``FluxMap.inverse_map``).
INVERSE_POINTS = 120


class FluxMap:
    """A flux map on a rectangular grid and its bicubic interpolation (read-only).

    Not a dataclass: its tables and splines are not parameters to list field by field;
    a scenario's record of it (its ``repr``) names the file, the grid, a digest of the
    table and the shift, so that a sweep's run key changes when the file does.

    Parameters
    ----------
    i_d, i_q : np.ndarray
        The grid's currents (A), increasing, at least four each.
    psi_d, psi_q : np.ndarray
        The flux linkages (V·s), shape (len(i_d), len(i_q)): element (k, j) at
        (i_d[k], i_q[j]).
    source : str
        Where the map comes from (a file name), for messages.
    i_d_shift : float
        A d-axis current (A) added to i_d before the map is read: the magnets at another
        temperature as a change of their equivalent current (``with_no_load_flux``).
    """

    i_d: np.ndarray
    i_q: np.ndarray
    psi_d: np.ndarray
    psi_q: np.ndarray
    source: str
    i_d_shift: float
    _spline_d: RectBivariateSpline
    _spline_q: RectBivariateSpline
    # The inverse map, built on first use and shared with ``with_no_load_flux``'s copies
    # (the shift moves the currents, not the fluxes): [(flux box, i_d spline, i_q spline)].
    _inverse: list

    def __init__(
        self,
        i_d: np.ndarray,
        i_q: np.ndarray,
        psi_d: np.ndarray,
        psi_q: np.ndarray,
        source: str = "flux map",
        i_d_shift: float = 0.0,
    ) -> None:
        self.source, self.i_d_shift = str(source), float(i_d_shift)
        where = self.source
        given = {"i_d": i_d, "i_q": i_q, "psi_d": psi_d, "psi_q": psi_q}
        axes = {}
        for name in ("i_d", "i_q"):
            a = np.asarray(given[name], dtype=float)
            if a.ndim != 1 or a.size < MIN_POINTS:
                raise ParameterError(
                    f"{where}: {name}: needs at least {MIN_POINTS} grid values (a cubic "
                    f"spline), has {a.size}"
                )
            if not np.all(np.isfinite(a)):
                raise ParameterError(f"{where}: {name}: not every value is a finite number")
            if not np.all(np.diff(a) > 0.0):
                raise ParameterError(f"{where}: {name}: the grid values must increase")
            axes[name] = a
        shape = (axes["i_d"].size, axes["i_q"].size)
        for name in ("psi_d", "psi_q"):
            m = np.array(given[name], dtype=float)
            if m.shape != shape:
                hint = " (transpose it: rows follow i_d)" if m.shape == shape[::-1] else ""
                raise ParameterError(
                    f"{where}: {name} is {m.shape[0] if m.ndim else 0} x "
                    f"{m.shape[1] if m.ndim > 1 else 0}, the grid {shape[0]} x {shape[1]}{hint}"
                )
            bad = np.argwhere(~np.isfinite(m))
            if bad.size:
                k, j = bad[0]
                raise ParameterError(
                    f"{where}: {name} at (i_d, i_q) = ({axes['i_d'][k]:g}, "
                    f"{axes['i_q'][j]:g}) A is not a finite number ({m[k, j]!r})"
                )
            m.flags.writeable = False
            setattr(self, name, m)
        if not math.isfinite(self.i_d_shift):
            raise ParameterError(f"{where}: i_d_shift must be finite")
        for name in ("i_d", "i_q"):
            a = np.array(axes[name])
            a.flags.writeable = False
            setattr(self, name, a)
        self._spline_d = RectBivariateSpline(self.i_d, self.i_q, self.psi_d, s=0)
        self._spline_q = RectBivariateSpline(self.i_d, self.i_q, self.psi_q, s=0)
        self._inverse = []

    def __repr__(self) -> str:
        digest = hashlib.sha256()
        for a in (self.i_d, self.i_q, self.psi_d, self.psi_q):
            digest.update(np.ascontiguousarray(a).tobytes())
        return (
            f"FluxMap({self.source!r}, {self.i_d.size} x {self.i_q.size}, sha256 "
            f"{digest.hexdigest()[:16]}, i_d_shift={self.i_d_shift!r})"
        )

    # --- the map: ψ(i) and ∂ψ/∂i -------------------------------------------------------

    def _clamp(self, i_d: float, i_q: float) -> tuple[float, float]:
        x = i_d + self.i_d_shift
        return min(max(x, self.i_d[0]), self.i_d[-1]), min(max(i_q, self.i_q[0]), self.i_q[-1])

    def flux(self, i_d: float, i_q: float) -> tuple[float, float]:
        """(ψ_d, ψ_q) (V·s) at the currents (A)."""
        return self.flux_and_inductances(i_d, i_q)[0]

    def inductances(self, i_d: float, i_q: float) -> np.ndarray:
        """∂(ψ_d, ψ_q)/∂(i_d, i_q) (H) at the currents (A): [[L_dd, L_dq], [L_qd, L_qq]]."""
        return np.array(self.flux_and_inductances(i_d, i_q)[1])

    def flux_and_inductances(
        self, i_d: float, i_q: float
    ) -> tuple[tuple[float, float], tuple[tuple[float, float], tuple[float, float]]]:
        """(ψ_d, ψ_q) and ((L_dd, L_dq), (L_qd, L_qq)) at the currents (A), in one pass."""
        x, y = self._clamp(i_d, i_q)
        sd, sq = self._spline_d, self._spline_q
        L_dd = float(sd(x, y, dx=1, grid=False))
        L_dq = float(sd(x, y, dy=1, grid=False))
        L_qd = float(sq(x, y, dx=1, grid=False))
        L_qq = float(sq(x, y, dy=1, grid=False))
        psi_d, psi_q = float(sd(x, y, grid=False)), float(sq(x, y, grid=False))
        ex, ey = i_d + self.i_d_shift - x, i_q - y  # beyond the grid: first order
        if ex != 0.0 or ey != 0.0:
            psi_d += L_dd * ex + L_dq * ey
            psi_q += L_qd * ex + L_qq * ey
        return (psi_d, psi_q), ((L_dd, L_dq), (L_qd, L_qq))

    def flux_array(self, i_d: np.ndarray, i_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``flux`` of arrays of currents (A), elementwise."""
        x = np.asarray(i_d, dtype=float) + self.i_d_shift
        y = np.asarray(i_q, dtype=float)
        cx, cy = np.clip(x, self.i_d[0], self.i_d[-1]), np.clip(y, self.i_q[0], self.i_q[-1])
        ex, ey = x - cx, y - cy
        out = []
        for s in (self._spline_d, self._spline_q):
            out.append(s.ev(cx, cy) + s.ev(cx, cy, dx=1) * ex + s.ev(cx, cy, dy=1) * ey)
        return out[0], out[1]

    def inductances_array(self, i_d: np.ndarray, i_q: np.ndarray) -> np.ndarray:
        """``inductances`` of arrays of currents: shape (2, 2, *i_d.shape)."""
        x = np.clip(np.asarray(i_d, dtype=float) + self.i_d_shift, self.i_d[0], self.i_d[-1])
        y = np.clip(np.asarray(i_q, dtype=float), self.i_q[0], self.i_q[-1])
        sd, sq = self._spline_d, self._spline_q
        return np.array(
            [[sd.ev(x, y, dx=1), sd.ev(x, y, dy=1)], [sq.ev(x, y, dx=1), sq.ev(x, y, dy=1)]]
        )

    # --- its inverse: i(ψ) --------------------------------------------------------------

    def currents(
        self, psi_d: float, psi_q: float, guess: tuple[float, float] | None = None
    ) -> tuple[float, float]:
        """(i_d, i_q) (A) that carry the flux linkages (V·s): the inverse map within the
        fluxes of the grid (``inverse_map``), Newton's method on the map beyond them
        (from ``guess``, default the currents of the no-load inductances)."""
        (lo_d, hi_d, lo_q, hi_q), spline_d, spline_q = self.inverse_map()
        if lo_d <= psi_d <= hi_d and lo_q <= psi_q <= hi_q:
            i_d = float(spline_d(psi_d, psi_q, grid=False)) - self.i_d_shift
            return i_d, float(spline_q(psi_d, psi_q, grid=False))
        return self.currents_and_inductances(psi_d, psi_q, guess)[0]

    def inverse_map(self) -> tuple[tuple[float, float, float, float], Any, Any]:
        """((ψ_d min, ψ_d max, ψ_q min, ψ_q max) (V·s), i_d(ψ), i_q(ψ) splines of the map
        without ``i_d_shift``): the map's inverse solved once by Newton at the nodes of
        an ``INVERSE_POINTS`` square grid over the fluxes of the map's grid and
        interpolated by bicubic splines (benchmarks/flux_map.py: within 3e-6 A of Newton
        on the shipped map, a tenth of the time per call)."""
        if not self._inverse:
            box = (
                float(self.psi_d.min()),
                float(self.psi_d.max()),
                float(self.psi_q.min()),
                float(self.psi_q.max()),
            )
            pd = np.linspace(box[0], box[1], INVERSE_POINTS)
            pq = np.linspace(box[2], box[3], INVERSE_POINTS)
            D, Q = np.meshgrid(pd, pq, indexing="ij")
            i_d, i_q = self.currents_array(D, Q)
            if not (np.isfinite(i_d).all() and np.isfinite(i_q).all()):
                k = np.argwhere(~np.isfinite(i_d) | ~np.isfinite(i_q))[0]
                raise ParameterError(
                    f"{self.source}: no currents found for psi = ({pd[k[0]]:g}, "
                    f"{pq[k[1]]:g}) V·s, within the map's fluxes: not invertible there"
                )
            spline_d = RectBivariateSpline(pd, pq, i_d + self.i_d_shift, s=0)
            self._inverse.append((box, spline_d, RectBivariateSpline(pd, pq, i_q, s=0)))
        return self._inverse[0]

    def currents_and_inductances(
        self, psi_d: float, psi_q: float, guess: tuple[float, float] | None = None
    ) -> tuple[tuple[float, float], tuple[tuple[float, float], tuple[float, float]]]:
        """The currents (A) of the flux linkages (V·s) by Newton's method on the map from
        ``guess`` (default the currents of the no-load inductances), to 1e-9 A, and the
        incremental inductances there (the last Newton step's)."""
        if guess is None:
            i_d, i_q = self._linear_guess(psi_d, psi_q)
        else:
            i_d, i_q = guess
        for _ in range(50):
            (f_d, f_q), ((a, b), (c, d)) = self.flux_and_inductances(i_d, i_q)
            r_d, r_q = psi_d - f_d, psi_q - f_q
            det = a * d - b * c
            step_d, step_q = (d * r_d - b * r_q) / det, (a * r_q - c * r_d) / det
            i_d, i_q = i_d + step_d, i_q + step_q
            if abs(step_d) <= NEWTON_TOL_A and abs(step_q) <= NEWTON_TOL_A:
                return (i_d, i_q), ((a, b), (c, d))
        raise ParameterError(
            f"{self.source}: no currents found for ψ = ({psi_d:g}, {psi_q:g}) V·s (Newton "
            "did not converge)"
        )

    def current_jacobian(
        self, psi_d: float, psi_q: float, guess: tuple[float, float] | None = None
    ) -> np.ndarray:
        """∂(i_d, i_q)/∂(ψ_d, ψ_q) (1/H) at the flux linkages: the inverse of the
        incremental inductance matrix at their currents."""
        (i_d, i_q) = self.currents(psi_d, psi_q, guess)
        return np.linalg.inv(self.inductances(i_d, i_q))

    def currents_array(self, psi_d: np.ndarray, psi_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``currents`` of arrays of flux linkages, elementwise (vectorised Newton on the
        points not yet converged); NaN where it does not converge in 30 steps (fluxes
        far beyond the grid's)."""
        psi_d, psi_q = np.asarray(psi_d, dtype=float), np.asarray(psi_q, dtype=float)
        g_d, g_q = self._linear_guess(psi_d.ravel(), psi_q.ravel())
        out_d, out_q = np.full(g_d.shape, np.nan), np.full(g_q.shape, np.nan)
        todo = np.arange(g_d.size)
        i_d, i_q, p_d, p_q = g_d, g_q, psi_d.ravel(), psi_q.ravel()
        for _ in range(30):
            f_d, f_q = self.flux_array(i_d, i_q)
            (a, b), (c, d) = self.inductances_array(i_d, i_q)
            r_d, r_q = p_d - f_d, p_q - f_q
            det = a * d - b * c
            step_d, step_q = (d * r_d - b * r_q) / det, (a * r_q - c * r_d) / det
            i_d, i_q = i_d + step_d, i_q + step_q
            done = (np.abs(step_d) <= NEWTON_TOL_A) & (np.abs(step_q) <= NEWTON_TOL_A)
            out_d[todo[done]], out_q[todo[done]] = i_d[done], i_q[done]
            keep = ~done
            if not keep.any():
                break
            todo, i_d, i_q, p_d, p_q = todo[keep], i_d[keep], i_q[keep], p_d[keep], p_q[keep]
        return out_d.reshape(psi_d.shape), out_q.reshape(psi_q.shape)

    def _linear_guess(self, psi_d, psi_q):  # type: ignore[no-untyped-def]
        (p_d, p_q), ((a, b), (c, d)) = self.flux_and_inductances(0.0, 0.0)
        det = a * d - b * c
        r_d, r_q = psi_d - p_d, psi_q - p_q
        return (d * r_d - b * r_q) / det, (a * r_q - c * r_d) / det

    # --- the no-load flux, temperature and coverage ------------------------------------

    @property
    def psi_f(self) -> float:
        """The no-load d-axis flux linkage ψ_d(0, 0) (V·s)."""
        return self.flux(0.0, 0.0)[0]

    def with_no_load_flux(self, psi_f: float) -> FluxMap:
        """The map with the magnets' flux changed so that ψ_d(0, 0) = ``psi_f``: the
        magnets as a current source on the d axis (as in the algebraic model, where i_f
        follows ψ_f), the map shifted along i_d by the change of that current."""
        shift, sd = self.i_d_shift, self._spline_d
        for _ in range(50):
            x = min(max(shift, self.i_d[0]), self.i_d[-1])
            f_d = float(sd(x, 0.0, grid=False)) + float(sd(x, 0.0, dx=1, grid=False)) * (shift - x)
            step = (psi_f - f_d) / float(sd(x, 0.0, dx=1, grid=False))
            shift += step
            if abs(step) <= NEWTON_TOL_A:
                shifted = FluxMap(self.i_d, self.i_q, self.psi_d, self.psi_q, self.source, shift)
                shifted._inverse = self._inverse  # the same fluxes
                return shifted
        raise ParameterError(f"{self.source}: no d-axis shift gives psi_f = {psi_f:g} V·s")

    def check_covers(self, i_peak: float) -> None:
        """ParameterError unless the grid covers the current circle |i| ≤ i_peak (A) (with
        ``i_d_shift``: the circle as the map reads it)."""
        lo_d, hi_d = -i_peak + self.i_d_shift, i_peak + self.i_d_shift
        tol = 1e-9 * i_peak
        if (
            lo_d < self.i_d[0] - tol
            or hi_d > self.i_d[-1] + tol
            or -i_peak < self.i_q[0] - tol
            or i_peak > self.i_q[-1] + tol
        ):
            shifted = (
                f" (the magnets' temperature moves it by {self.i_d_shift:+.1f} A in d)"
                if self.i_d_shift
                else ""
            )
            raise ParameterError(
                f"{self.source}: the grid (i_d {self.i_d[0]:g} to {self.i_d[-1]:g} A, i_q "
                f"{self.i_q[0]:g} to {self.i_q[-1]:g} A) does not cover the current circle "
                f"|i| <= {i_peak:g} A{shifted}: it needs i_d from {lo_d:g} to {hi_d:g} A "
                f"and i_q from {-i_peak:g} to {i_peak:g} A"
            )

    # --- the checks when read ----------------------------------------------------------

    def check_invertible(self) -> None:
        """ParameterError unless the incremental inductance matrix's symmetric part is
        positive definite at every grid point and every cell's middle (a map with that
        on a convex region is strictly monotone, so one-to-one)."""
        x = np.sort(np.concatenate([self.i_d, 0.5 * (self.i_d[1:] + self.i_d[:-1])]))
        y = np.sort(np.concatenate([self.i_q, 0.5 * (self.i_q[1:] + self.i_q[:-1])]))
        X, Y = np.meshgrid(x, y, indexing="ij")
        (a, b), (c, d) = self.inductances_array(X - self.i_d_shift, Y)
        m = 0.5 * (b + c)
        bad = ~((a > 0.0) & (d > 0.0) & (a * d - m * m > 0.0))
        if bad.any():
            k, j = np.argwhere(bad)[0]
            raise ParameterError(
                f"{self.source}: not invertible: at (i_d, i_q) = ({x[k]:g}, {y[j]:g}) A the "
                f"incremental inductances are L_dd = {a[k, j]:.4g} H, L_qq = {d[k, j]:.4g} H,"
                f" L_dq = {m[k, j]:.4g} H; they must be positive (definite): each flux must "
                "rise with its own current"
            )

    def reciprocity(self) -> tuple[float, float]:
        """(the largest |∂ψ_d/∂i_q − ∂ψ_q/∂i_d| over the grid points (H), the scale it is
        judged against (H): the largest cross term, at least 1 % of the smallest self
        inductance)."""
        X, Y = np.meshgrid(self.i_d, self.i_q, indexing="ij")
        (a, b), (c, d) = self.inductances_array(X - self.i_d_shift, Y)
        cross = max(float(np.abs(b).max()), float(np.abs(c).max()))
        floor = 0.01 * float(min(a.min(), d.min()))
        return float(np.abs(b - c).max()), max(cross, floor)

    def check_reciprocal(self) -> float:
        """The reciprocity error as a share of the cross terms, logged (a note, or a
        warning above ``RECIPROCITY_WARNING``); ParameterError above
        ``RECIPROCITY_ERROR``."""
        error, scale = self.reciprocity()
        share = error / scale
        line = (
            f"{self.source}: {self.i_d.size} x {self.i_q.size} flux map; largest "
            f"|dpsi_d/di_q - dpsi_q/di_d| {error:.3g} H, {100 * share:.3g} % of the cross "
            f"terms ({scale:.3g} H)"
        )
        if share > RECIPROCITY_ERROR:
            raise ParameterError(
                f"{line}: above {100 * RECIPROCITY_ERROR:g} %, not one machine's map "
                "(check the columns: an axis or a sign)"
            )
        if share > RECIPROCITY_WARNING:
            logger.warning(f"{line}: above {100 * RECIPROCITY_WARNING:g} %, not reciprocal")
        else:
            logger.info(line)
        return share


def checked(flux_map: FluxMap) -> FluxMap:
    """``flux_map`` after the checks of a map that is read: invertible, reciprocal."""
    flux_map.check_invertible()
    flux_map.check_reciprocal()
    return flux_map


# --- files ----------------------------------------------------------------------------


def read_flux_map(path: str | Path) -> FluxMap:
    """The flux map of a CSV or MAT file (the layouts of the module docstring), checked;
    ParameterError naming the file and what is wrong."""
    path = Path(os.path.normpath(path))
    if not path.is_file():
        raise ParameterError(f"{path}: flux map not found")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        i_d, i_q, psi_d, psi_q = _read_csv(path)
    elif suffix == ".mat":
        i_d, i_q, psi_d, psi_q = _read_mat(path)
    else:
        raise ParameterError(f"{path}: a flux map is a .csv or a .mat file")
    return checked(FluxMap(i_d, i_q, psi_d, psi_q, str(path)))


def _read_csv(path: Path):  # type: ignore[no-untyped-def]
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError(f"{path}: not readable as a text file ({exc})") from None
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1)]
    lines = [(n, line) for n, line in lines if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ParameterError(f"{path}: empty (needs a header row {', '.join(COLUMNS)})")
    rows = list(csv.reader([line for _, line in lines]))
    header = [h.strip() for h in rows[0]]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ParameterError(
            f"{path}: missing column(s) {', '.join(missing)} in the header row (needs "
            f"{', '.join(COLUMNS)}; has {', '.join(header)})"
        )
    index = [header.index(c) for c in COLUMNS]
    data = np.empty((len(rows) - 1, 4))
    for r, (row, (n, _)) in enumerate(zip(rows[1:], lines[1:], strict=True)):
        if len(row) != len(header):
            raise ParameterError(f"{path}: line {n}: {len(row)} fields, the header {len(header)}")
        for c, column in enumerate(index):
            try:
                value = float(row[column])
            except ValueError:
                raise ParameterError(
                    f"{path}: line {n}: {COLUMNS[c]} = {row[column].strip()!r} is not a number"
                ) from None
            if not math.isfinite(value):
                raise ParameterError(f"{path}: line {n}: {COLUMNS[c]} = {value} (NaN or inf)")
            data[r, c] = value
    i_d, i_q = np.unique(data[:, 0]), np.unique(data[:, 1])
    k = np.searchsorted(i_d, data[:, 0])
    j = np.searchsorted(i_q, data[:, 1])
    count = np.zeros((i_d.size, i_q.size), dtype=int)
    np.add.at(count, (k, j), 1)
    if (count > 1).any():
        a, b = np.argwhere(count > 1)[0]
        raise ParameterError(
            f"{path}: (i_d, i_q) = ({i_d[a]:g}, {i_q[b]:g}) A appears {count[a, b]} times"
        )
    if (count == 0).any():
        a, b = np.argwhere(count == 0)[0]
        raise ParameterError(
            f"{path}: not a rectangular grid: {i_d.size} i_d values and {i_q.size} i_q values "
            f"need {i_d.size * i_q.size} rows, there are {len(data)}; (i_d, i_q) = "
            f"({i_d[a]:g}, {i_q[b]:g}) A is missing"
        )
    psi_d, psi_q = np.empty(count.shape), np.empty(count.shape)
    psi_d[k, j], psi_q[k, j] = data[:, 2], data[:, 3]
    return i_d, i_q, psi_d, psi_q


def _read_mat(path: Path):  # type: ignore[no-untyped-def]
    from scipy.io import loadmat

    try:
        content = loadmat(str(path))
    except NotImplementedError:
        raise ParameterError(
            f"{path}: a MATLAB v7.3 (HDF5) file; save it with save(..., '-v7')"
        ) from None
    except Exception as exc:  # scipy raises ValueError, TypeError, ... on a bad file
        raise ParameterError(f"{path}: not a readable .mat file ({exc})") from None
    missing = [c for c in COLUMNS if c not in content]
    if missing:
        raise ParameterError(
            f"{path}: missing variable(s) {', '.join(missing)} (needs {', '.join(COLUMNS)})"
        )
    out = []
    for name in COLUMNS:
        try:
            value = np.asarray(content[name], dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"{path}: {name} is not numeric") from None
        if name in ("i_d_A", "i_q_A"):
            if value.ndim > 2 or min(value.shape, default=0) > 1:
                raise ParameterError(f"{path}: {name} must be a vector, is {value.shape}")
            value = value.ravel()
        out.append(value)
    for name, value in zip(COLUMNS, out, strict=True):
        if not np.all(np.isfinite(value)):
            raise ParameterError(f"{path}: {name} holds NaN or inf")
    return tuple(out)


def write_flux_map_csv(path: str | Path, flux_map: FluxMap, comment: str = "") -> None:
    """The map as a CSV file of the layout ``read_flux_map`` reads (rows i_d-major),
    ``comment`` in ``#`` lines above the header."""
    lines = [f"# {line}".rstrip() for line in comment.splitlines()] + [",".join(COLUMNS)]
    for k, i_d in enumerate(flux_map.i_d):
        for j, i_q in enumerate(flux_map.i_q):
            row = (i_d, i_q, flux_map.psi_d[k, j], flux_map.psi_q[k, j])
            lines.append(",".join(repr(float(v)) for v in row))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def tabulate(
    saturation: SaturationParams, i_d: np.ndarray, i_q: np.ndarray, source: str = "tabulated"
) -> FluxMap:
    """The algebraic model's flux map on the grid ``i_d`` × ``i_q`` (A): its ψ(i) by
    Newton (``plant.saturation.fluxes``) at every grid point."""
    from pmsg_nmpc.plant.saturation import fluxes

    psi_d, psi_q = np.empty((len(i_d), len(i_q))), np.empty((len(i_d), len(i_q)))
    for k, x in enumerate(i_d):
        guess = None
        for j, y in enumerate(i_q):
            guess = fluxes(float(x), float(y), saturation, guess)
            psi_d[k, j], psi_q[k, j] = guess
    return FluxMap(np.asarray(i_d, float), np.asarray(i_q, float), psi_d, psi_q, source)


class MapMagnetics:
    """A plant's magnetics from a flux map: ``currents`` of a flux from the inverse map
    (beyond the map's fluxes by Newton, warm-started from the last currents),
    ``fluxes`` of currents read off the map. One per plant: the warm start is its own
    history, so a run does not depend on another run's."""

    def __init__(self, flux_map: FluxMap) -> None:
        self.flux_map = flux_map
        self._last: tuple[float, float] | None = None

    def currents(self, psi_d: float, psi_q: float) -> tuple[float, float]:
        """(i_d, i_q) (A) at the flux linkages (V·s)."""
        self._last = self.flux_map.currents(psi_d, psi_q, self._last)
        return self._last

    def fluxes(
        self, i_d: float, i_q: float, guess: tuple[float, float] | None = None
    ) -> tuple[float, float]:
        """(ψ_d, ψ_q) (V·s) at the currents (A), read off the map (``guess`` unused: the
        map is explicit in this direction)."""
        return self.flux_map.flux(i_d, i_q)


# The shipped example map (sim/scenarios/maps/bmw_i3_fit.csv): the shipped BMW i3 fit
# (``SaturationParams()``) tabulated every 25 A, i_d from -500 to 450 A and i_q from
# -450 to 450 A: the current circle of 400 A with room for the magnets' temperature
# (120 °C moves it by -51 A in d, -40 °C by +31 A). Generated from the fit, not FEM.
BMW_I3_FIT_I_D = np.linspace(-500.0, 450.0, 39)
BMW_I3_FIT_I_Q = np.linspace(-450.0, 450.0, 37)


def bmw_i3_fit_map() -> FluxMap:
    """The shipped BMW i3 fit tabulated on the example map's grid."""
    from pmsg_nmpc.plant.saturation import SaturationParams

    return tabulate(SaturationParams(), BMW_I3_FIT_I_D, BMW_I3_FIT_I_Q, "bmw_i3_fit")
