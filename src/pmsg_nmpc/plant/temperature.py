"""The machine's temperatures: the magnets' flux and the winding's resistance.

The machine's data (Table I) are taken as its values at the reference temperature
(20 °C). At magnet temperature T_m and winding temperature T_w the plant is

    λ_m(T_m) = λ_m,20 (1 + α_Br (T_m − 20 °C))
    r_s(T_w) = r_s,20 (1 + α_Cu (T_w − 20 °C))

α_Br: the reversible temperature coefficient of the remanence of sintered NdFeB, −0.08
to −0.13 %/K by grade in manufacturers' data sheets; −0.12 %/K (a common N-grade value)
is the default, an assumption, not a datum of the BMW i3's magnets. The magnet flux
linkage is taken proportional to the remanence (a linear magnetic circuit of fixed
geometry); irreversible demagnetisation is not modelled. α_Cu = 0.393 %/K: annealed
copper at 20 °C (the International Annealed Copper Standard, IEC 60028). The
inductances are left as they are (the magnets' recoil permeability changes little with
temperature).

A temperature may be a profile over the run: a list of ``[t_s, °C]`` points, linear
between them and held before the first and after the last (``[plant.temperature]
magnet_C = [[0.0, 20.0], [0.4, 120.0]]``). ``TemperatureProfilePlant`` then moves the
averaged plant's λ_m and r_s along it; the machine the scenario reports as the plant's
(``Scenario.plant_machine``, the metrics' optimum) is the one at t = 0.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from pmsg_nmpc.params import MachineParams, ParameterError

Profile = tuple[tuple[float, float], ...]  # (t_s, °C) points

ALPHA_BR_NDFEB = -0.0012  # 1/K, reversible coefficient of sintered NdFeB's remanence
ALPHA_CU = 0.00393  # 1/K, annealed copper's resistance at 20 °C (IEC 60028)
REFERENCE_C = 20.0  # °C, the temperature of the machine's data

# The range in which the linear coefficients are used (°C); beyond ≈ 150-200 °C NdFeB
# demagnetises irreversibly, which is not modelled.
RANGE_C = (-40.0, 200.0)


@dataclass(frozen=True)
class TemperatureParams:
    """The temperatures of the plant's machine (``[plant.temperature]``).

    Parameters
    ----------
    magnet_C : float or profile
        Magnet temperature (°C), or a profile: ``((t_s, °C), ...)``, times in s,
        non-decreasing, linear between points and held outside them.
    winding_C : float or profile
        Stator winding temperature (°C), likewise.
    alpha_Br_per_K : float
        Temperature coefficient of the magnets' remanence, so of λ_m (1/K).
    alpha_Cu_per_K : float
        Temperature coefficient of the winding's resistance (1/K).
    """

    magnet_C: float | Profile = REFERENCE_C
    winding_C: float | Profile = REFERENCE_C
    alpha_Br_per_K: float = ALPHA_BR_NDFEB
    alpha_Cu_per_K: float = ALPHA_CU

    def __post_init__(self) -> None:
        for name in ("magnet_C", "winding_C"):
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                object.__setattr__(self, name, _profile(name, value))
                values = [c for _, c in getattr(self, name)]
            else:
                values = [value]
            for c in values:
                if not (isinstance(c, (int, float)) and math.isfinite(c)) or not (
                    RANGE_C[0] <= c <= RANGE_C[1]
                ):
                    raise ParameterError(
                        f"{name} = {value!r}: must be in [{RANGE_C[0]:g}, {RANGE_C[1]:g}] °C "
                        "(the range of the linear temperature coefficients)"
                    )
        if not (math.isfinite(self.alpha_Br_per_K) and -0.005 <= self.alpha_Br_per_K <= 0.0):
            raise ParameterError(
                f"alpha_Br_per_K = {self.alpha_Br_per_K!r}: must be in [-0.005, 0] (1/K)"
            )
        if not (math.isfinite(self.alpha_Cu_per_K) and 0.0 <= self.alpha_Cu_per_K <= 0.01):
            raise ParameterError(
                f"alpha_Cu_per_K = {self.alpha_Cu_per_K!r}: must be in [0, 0.01] (1/K)"
            )

    @property
    def is_profile(self) -> bool:
        """Whether a temperature changes over the run."""
        return isinstance(self.magnet_C, tuple) or isinstance(self.winding_C, tuple)

    def at(self, t_s: float) -> TemperatureParams:
        """The constant temperatures at time ``t_s`` (s)."""
        return replace(
            self, magnet_C=_value_at(self.magnet_C, t_s), winding_C=_value_at(self.winding_C, t_s)
        )


def _profile(name: str, points: Any) -> Profile:
    try:
        profile = tuple((float(t), float(c)) for t, c in points)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} = {points!r}: a profile is a list of [t_s, °C]") from None
    times = [t for t, _ in profile]
    if not profile or not all(math.isfinite(t) for t in times) or times != sorted(times):
        raise ParameterError(f"{name} = {points!r}: the times must be finite and non-decreasing")
    return profile


def _value_at(value: float | Profile, t_s: float) -> float:
    if not isinstance(value, tuple):
        return float(value)
    times = [t for t, _ in value]
    k = bisect.bisect_right(times, t_s)
    if k == 0:
        return value[0][1]
    if k == len(value):
        return value[-1][1]
    (t0, c0), (t1, c1) = value[k - 1], value[k]
    return c0 + (c1 - c0) * (t_s - t0) / (t1 - t0)


def magnet_flux(lambda_20: float, magnet_C: float, alpha_Br_per_K: float = ALPHA_BR_NDFEB) -> float:
    """λ_m (V·s) at ``magnet_C`` (°C) of a machine whose λ_m at 20 °C is ``lambda_20``."""
    return lambda_20 * (1.0 + alpha_Br_per_K * (magnet_C - REFERENCE_C))


def winding_resistance(r_20: float, winding_C: float, alpha_Cu_per_K: float = ALPHA_CU) -> float:
    """r_s (Ω) at ``winding_C`` (°C) of a winding whose resistance at 20 °C is ``r_20``."""
    return r_20 * (1.0 + alpha_Cu_per_K * (winding_C - REFERENCE_C))


def machine_at(
    machine: MachineParams, temperature: TemperatureParams, t_s: float = 0.0
) -> MachineParams:
    """``machine`` (its data at 20 °C) at the magnet and winding temperatures given (of a
    profile: those at ``t_s``, s)."""
    if temperature.is_profile:
        temperature = temperature.at(t_s)
    assert isinstance(temperature.magnet_C, float | int)
    assert isinstance(temperature.winding_C, float | int)
    return replace(
        machine,
        lambda_m=magnet_flux(machine.lambda_m, temperature.magnet_C, temperature.alpha_Br_per_K),
        r_s=winding_resistance(machine.r_s, temperature.winding_C, temperature.alpha_Cu_per_K),
    )


# The plant's machine is renewed when a temperature has moved by this much (K): 0.01 K
# moves λ_m by 1.2e-5 of itself, far below anything the controllers resolve.
_RENEW_K = 0.01


class TemperatureProfilePlant:
    """A plant whose machine follows a temperature profile over the run (the averaged
    model's face; the plant it wraps must have ``set_machine``).

    ``machine_20`` is the machine at 20 °C (``[plant.machine]`` changes applied). Each
    ``advance`` takes the temperatures at the middle of its interval, the plant's clock
    starting at ``t_start`` (s: negative over the simulator's pre-roll, where the
    profile's first value holds).
    """

    def __init__(
        self, plant: Any, machine_20: MachineParams, temperature: TemperatureParams, t_start: float
    ) -> None:
        self.plant = plant
        self.machine_20 = machine_20
        self.temperature = temperature
        self.bus = plant.bus
        self.t = float(t_start)
        self._at: tuple[float, float] | None = None
        self._renew(self.t)

    def _renew(self, t_s: float) -> None:
        now = self.temperature.at(t_s)
        key = (float(now.magnet_C), float(now.winding_C))  # type: ignore[arg-type]
        if (
            self._at is None
            or max(abs(a - b) for a, b in zip(key, self._at, strict=True)) >= _RENEW_K
        ):
            self._at = key
            self.machine: MachineParams = machine_at(self.machine_20, now)  # what it is now
            self.plant.set_machine(self.machine)

    def advance(
        self,
        x: np.ndarray,
        d_dq: tuple[float, float],
        theta: float,
        omega_r: float,
        load_current: Callable[[float], float],
        dt: float,
        gates_on: bool = True,
    ) -> np.ndarray:
        self._renew(self.t + 0.5 * dt)
        self.t += dt
        return self.plant.advance(x, d_dq, theta, omega_r, load_current, dt, gates_on)
