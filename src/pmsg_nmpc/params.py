"""Machine and DC-bus parameters (SI units), presets and TOML loading.

A parameter file is TOML with a ``[machine]`` and/or a ``[bus]`` table whose keys are the
field names below (SI units, except ``n_max_rpm``). Scenario files use the same tables,
so a machine file is also a valid piece of a scenario.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any, TypeGuard, TypeVar

import numpy as np

from pmsg_nmpc.errors import ParameterError

Speed = TypeVar("Speed", float, np.ndarray)


def is_number(value: object) -> TypeGuard[float]:
    """True for a finite int or float (not a bool): the one check of a numeric input."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def require(condition: bool, name: str, value: object, rule: str) -> None:
    """ParameterError "name = value: must be rule" unless ``condition``."""
    if not condition:
        raise ParameterError(f"{name} = {value!r}: must be {rule}")


def _check_number(name: str, value: object) -> None:
    require(is_number(value), name, value, "a finite number")


@dataclass(frozen=True)
class MachineParams:
    """Interior PM synchronous machine in the rotor (dq) frame.

    Parameters
    ----------
    L_d : float
        d-axis inductance (H).
    L_q : float
        q-axis inductance (H).
    lambda_m : float
        Permanent-magnet flux linkage, peak per phase (V·s).
    r_s : float
        Stator resistance (Ω). Zero is allowed: the ideal lossless machine of the
        paper's Proposition 3; negative is an error.
    poles : int
        Number of poles (even); pole pairs = poles // 2.
    i_peak : float
        Phase-current limit, peak (A): the radius of the current circle.
    n_max_rpm : float
        Maximum mechanical speed (rpm).
    t_max : float
        Torque rating (N·m), informational.
    p_max : float
        Power rating (W), informational.
    """

    L_d: float
    L_q: float
    lambda_m: float
    r_s: float
    poles: int
    i_peak: float
    n_max_rpm: float
    t_max: float
    p_max: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "poles":
                ok = isinstance(value, int) and not isinstance(value, bool)
                require(ok, "poles", value, "an integer")
                require(value > 0 and value % 2 == 0, "poles", value, "even and positive")
                continue
            _check_number(f.name, value)
            if f.name == "r_s":
                require(value >= 0, f.name, value, "non-negative (Ω)")
            else:
                require(value > 0, f.name, value, "positive")

    @property
    def pole_pairs(self) -> int:
        """Number of pole pairs."""
        return self.poles // 2

    def omega_r(self, speed_rpm: Speed) -> Speed:
        """Electrical angular speed (rad/s) at a mechanical speed (rpm), scalar or array."""
        return speed_rpm * 2.0 * math.pi / 60.0 * self.pole_pairs

    def speed_rpm(self, omega_r: float) -> float:
        """Mechanical speed (rpm) at an electrical angular speed (rad/s)."""
        return omega_r / self.pole_pairs * 60.0 / (2.0 * math.pi)


@dataclass(frozen=True)
class BusParams:
    """DC bus: capacitor C with a parallel (bleeder) resistance R.

    The paper gives neither C nor R; the defaults are assumptions (1 mF, 10 kΩ).

    Parameters
    ----------
    C : float
        DC-link capacitance (F).
    R : float
        Parallel resistance (Ω).
    v_ref : float
        Bus-voltage reference v* (V).
    v_min, v_max : float
        Bus-voltage bounds of the NMPC (V), V_dc-min and V_dc-max of Table II.
    """

    C: float = 1e-3
    R: float = 10e3
    v_ref: float = 540.0
    v_min: float = 420.0
    v_max: float = 670.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            _check_number(f.name, value)
            require(value > 0, f.name, value, "positive")
        require(
            self.v_min < self.v_ref < self.v_max,
            "v_ref",
            self.v_ref,
            f"between v_min = {self.v_min} and v_max = {self.v_max}",
        )


def bmw_i3() -> MachineParams:
    """BMW i3 machine, Table I of the paper."""
    return MachineParams(
        L_d=0.090e-3,
        L_q=0.255e-3,
        lambda_m=0.0385,
        r_s=5.3e-3,
        poles=12,
        i_peak=400.0,
        n_max_rpm=11400.0,
        t_max=250.0,
        p_max=125e3,
    )


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax errors into ParameterError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ParameterError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ParameterError(f"{path}: is a folder, not a TOML file") from None
    except PermissionError:
        raise ParameterError(f"{path}: not readable (permission denied)") from None
    except UnicodeDecodeError:
        raise ParameterError(f"{path}: not a text file (TOML must be UTF-8)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def from_table(cls: type, table: Any, where: str) -> Any:
    """Build a parameter dataclass from a TOML table, with clear errors.

    Unknown keys, missing keys (those without a default) and wrong types are errors
    that name ``where`` (e.g. ``machine.toml [machine]``) and the key.
    """
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: must be a table")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ParameterError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}"
        )
    missing = [
        f.name
        for f in fields(cls)
        if f.name not in table and f.default is MISSING and f.default_factory is MISSING
    ]
    if missing:
        raise ParameterError(f"{where}: missing key(s) {', '.join(missing)}")
    for f in fields(cls):
        if f.name in table and not _has_type(table[f.name], str(f.type)):
            kind = _TYPE_WORDS.get(str(f.type), str(f.type))
            raise ParameterError(f"{where}: {f.name} = {table[f.name]!r}: must be {kind}")
    try:
        return cls(**table)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None


# What a TOML value must be for each annotation of the parameter dataclasses.
_TYPE_WORDS = {
    "float": "a finite number",
    "int": "an integer",
    "bool": "true or false",
    "str": "a string",
    "float | None": "a finite number",
    "tuple[float, float]": "a pair of finite numbers",
}


def _has_type(value: object, annotation: str) -> bool:
    if annotation == "float":
        return is_number(value)
    if annotation == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation == "bool":
        return isinstance(value, bool)
    if annotation == "str":
        return isinstance(value, str)
    if annotation == "float | None":
        return value is None or is_number(value)
    if annotation == "tuple[float, float]":
        return isinstance(value, list | tuple) and len(value) == 2 and all(map(is_number, value))
    return True  # any other annotation: the dataclass checks it


def load_machine(path: str | Path) -> MachineParams:
    """Load MachineParams from the ``[machine]`` table of a TOML file."""
    data = read_toml(path)
    if "machine" not in data:
        raise ParameterError(f"{path}: no [machine] table")
    return from_table(MachineParams, data["machine"], f"{path} [machine]")


def load_bus(path: str | Path) -> BusParams:
    """Load BusParams from the ``[bus]`` table of a TOML file (defaults where absent)."""
    data = read_toml(path)
    return from_table(BusParams, data.get("bus", {}), f"{path} [bus]")
