"""Scenarios: machine, bus, speed profile, loads, controller choice and tuning, duration.

A scenario is a TOML file (see ``scenarios/case1.toml``):

- top level: ``name``, ``description``, ``duration_s``, ``model`` ("averaged" or
  "switching"), ``controller`` ("nmpc", "nmpc-tuned", "pi-id0", "pi-mtpa" or
  "pi-mtpa-exact"),
  ``dead_time_s`` (the switching model's dead time, default 0; refused on the averaged
  model), ``device_drop_V`` and ``device_resistance_ohm`` (the switching model's
  conduction drop and on-resistance of each transistor and diode, default 0, refused on
  the averaged model: ``plant.switching``);
- ``[machine]`` (all MachineParams fields) and ``[bus]`` (BusParams, defaults where absent);
- ``[speed]``: ``speed_rpm = N`` (constant) or ``points = [[t_s, rpm], ...]``
  (piecewise linear, held after the last point);
- ``[[load]]`` segments, each with ``t_s`` (start) and ``type``: "constant_power"
  (``power_kw``, the load's own power, or ``bus_power_kw``, the total DC power at v_ref
  with the bleeder included; optionally an LC input filter ``filter_L_uH``,
  ``filter_C_uF``, ``filter_R_ohm`` that the stability analysis models), "resistive"
  (``resistance_ohm``) or "constant_current" (``current_A``);
- optional tuning tables ``[nmpc]``, ``[current_loop]``, ``[pi]`` with the fields of
  NmpcParams, CurrentLoopParams and PiParams;
- optional ``[plant.machine]`` and ``[plant.bus]``: what the plant really is, where it
  differs from the ``[machine]`` and ``[bus]`` that every controller is designed from;
  each key an absolute value or a relative change such as ``L_q = "+20%"``;
- optional ``[sensors]`` (what the controllers see, ``pmsg_nmpc.plant.sensors``),
  ``load_measured`` (false: the outer controller gets the estimate of a load observer
  tuned by ``[load_observer]``), ``initial_state`` ("steady" or "discharged", with an
  optional ``initial_v_dc``), ``[protection]`` (trip levels) and ``[requirements]``
  (what the run must show: ``sim.requirements``).

``scenario_keys()`` lists every key, per table (docs/simulation.md documents each one).
A top-level key written inside a table, a key that would do nothing and a plant
parameter far from the model's (a warning) are caught with a message saying why.
"""

from __future__ import annotations

import bisect
import logging
import math
import re
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from pmsg_nmpc.control.baselines import PiParams
from pmsg_nmpc.control.current_loop import CurrentLoopParams
from pmsg_nmpc.control.load_observer import LoadObserverParams
from pmsg_nmpc.control.nmpc.formulation import NmpcParams
from pmsg_nmpc.control.outer import OUTER_CONTROLLERS
from pmsg_nmpc.control.protection import ProtectionParams
from pmsg_nmpc.params import (
    BusParams,
    MachineParams,
    ParameterError,
    from_table,
    is_number,
    read_toml,
)
from pmsg_nmpc.plant.flux_map import FluxMap, read_flux_map
from pmsg_nmpc.plant.loads import (
    BrakeChopper,
    ConstantCurrentLoad,
    ConstantPowerLoad,
    LcInputFilter,
    Load,
    LoadProfile,
    ResistiveLoad,
)
from pmsg_nmpc.plant.saturation import Magnetics, SaturationParams
from pmsg_nmpc.plant.sensors import CHANNELS, ChannelParams, SensorParams
from pmsg_nmpc.plant.temperature import TemperatureParams, machine_at, magnet_flux
from pmsg_nmpc.sim.loop import V_CEILING_FRACTION
from pmsg_nmpc.sim.requirements import Requirements

logger = logging.getLogger("pmsg_nmpc")

MODELS = ("averaged", "switching")
INITIAL_STATES = ("steady", "discharged")
# Longest run per model (s): the recorded data take ≈ 4 MB per simulated second (the
# switching model keeps its switching intervals only over the metric and waveform windows).
MAX_DURATION_S = {"averaged": 60.0, "switching": 60.0}
MAX_PERIOD_RATIO = 100_000  # inner samples per outer period (the paper: 20)
_SAFE_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")
SHIPPED = ("case1", "case2")

# The keys of a scenario file (docs/simulation.md lists every one): the top-level keys
# that are not tables, the tables filled from a parameter dataclass, and the load types.
TOP_LEVEL_KEYS = (
    "name", "description", "duration_s", "model", "controller", "dead_time_s",
    "device_drop_V", "device_resistance_ohm", "load_measured", "initial_state",
    "initial_v_dc",
)  # fmt: skip
PARAMETER_TABLES: dict[str, type] = {
    "machine": MachineParams,
    "bus": BusParams,
    "nmpc": NmpcParams,
    "current_loop": CurrentLoopParams,
    "pi": PiParams,
    "plant.machine": MachineParams,
    "plant.bus": BusParams,
    "plant.temperature": TemperatureParams,
    "plant.saturation": SaturationParams,
    "load_observer": LoadObserverParams,
    "protection": ProtectionParams,
    "requirements": Requirements,
}
FILTER_KEYS = ("filter_L_uH", "filter_C_uF", "filter_R_ohm")  # a load's LC input filter
UVLO_KEYS = ("uvlo_V", "uvlo_hysteresis_V")  # a load's undervoltage lockout
CHOPPER_KEYS = ("threshold_V", "resistance_ohm", "hysteresis_V")  # [bus.chopper]
LOAD_KEYS = {
    "constant_power": ("power_kw", "bus_power_kw", "v_knee_V", *UVLO_KEYS, *FILTER_KEYS),
    "resistive": ("resistance_ohm",),
    "constant_current": ("current_A",),
}
# Fields of a parameter table that a run sets itself: refused in a file, with the reason.
SET_BY_THE_RUN = {
    ("load_observer", "T_s"): "the observer runs every inner sample, at [current_loop] T_s",
}
# A plant parameter this many times the model's (or this share of it) is most likely
# a slip, such as an absolute value written for a relative change: it is warned about.
PLANT_FACTOR_WARNING = 3.0


def scenario_keys() -> dict[str, tuple[str, ...]]:
    """Every key a scenario file may hold, by table: "" is the top level (its tables
    under their own names), "load" each ``[[load]]`` table, "sensors.<channel>" each
    channel table of ``[sensors]`` (``[sensors.v_dc]``, ...)."""
    tables = ["speed", "load", "sensors", *PARAMETER_TABLES]
    keys: dict[str, tuple[str, ...]] = {
        "": (*TOP_LEVEL_KEYS, *sorted({t.split(".")[0] for t in tables})),
        "speed": ("speed_rpm", "points"),
        "load": ("t_s", "type", *(k for keys in LOAD_KEYS.values() for k in keys)),
        "plant": ("machine", "bus", "temperature", "saturation"),
        "bus.chopper": CHOPPER_KEYS,
        "sensors": ("seed", *CHANNELS),
        "sensors.<channel>": tuple(f.name for f in fields(ChannelParams)),
    }
    for table, cls in PARAMETER_TABLES.items():
        keys[table] = tuple(f.name for f in fields(cls) if (table, f.name) not in SET_BY_THE_RUN)
    keys["bus"] = (*keys["bus"], "chopper")
    keys["plant.saturation"] = (*keys["plant.saturation"], "flux_map")
    return keys


def shipped_limit_cases() -> tuple[str, ...]:
    """Names of the scenarios where the limits bind in transients, ``limits/<name>``
    (``scenarios/limits/*.toml``; docs/comparison.md)."""
    folder = resources.files("pmsg_nmpc.sim.scenarios") / "limits"
    return tuple(
        sorted(f"limits/{f.name[:-5]}" for f in folder.iterdir() if f.name.endswith(".toml"))
    )


def shipped_faults() -> tuple[str, ...]:
    """Names of the fault library, ``faults/<name>`` (``scenarios/faults/*.toml``)."""
    folder = resources.files("pmsg_nmpc.sim.scenarios") / "faults"
    return tuple(
        sorted(f"faults/{f.name[:-5]}" for f in folder.iterdir() if f.name.endswith(".toml"))
    )


@dataclass(frozen=True)
class SpeedProfile:
    """Mechanical speed, piecewise linear through ``points`` = ((t_s, speed_rpm), ...)."""

    points: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        times = [t for t, _ in self.points]
        if not all(is_number(t) and is_number(n) for t, n in self.points):
            raise ParameterError(f"[speed] points {list(self.points)}: must be finite numbers")
        if not self.points or times[0] != 0.0:
            raise ParameterError("[speed] points: must start at t_s = 0")
        if any(b <= a for a, b in zip(times, times[1:], strict=False)):
            raise ParameterError(f"[speed] points: times {times} must increase")
        if any(not n > 0 for _, n in self.points):
            raise ParameterError("[speed] speed_rpm: must be positive (generating)")

    def rpm(self, t: float) -> float:
        """Speed (rpm) at time t (s)."""
        times = [p[0] for p in self.points]
        k = bisect.bisect_right(times, t) - 1
        if k >= len(self.points) - 1:
            return self.points[-1][1]
        (t0, n0), (t1, n1) = self.points[k], self.points[k + 1]
        return n0 + (n1 - n0) * (t - t0) / (t1 - t0)

    @property
    def is_constant(self) -> bool:
        return len({n for _, n in self.points}) == 1


# (key, value): an absolute value in SI units, or a relative change such as "+20%".
ParameterChanges = tuple[tuple[str, float | str], ...]
_RELATIVE = re.compile(r"\s*([+-]?\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)\s*%\s*")


def apply_changes(params: Any, changes: ParameterChanges, where: str) -> Any:
    """``params`` (a frozen parameter dataclass) with each (key, value) applied.

    A number replaces the key's value; a string "+20%" or "-5 %" scales it by 1.2 or 0.95.
    """
    names = {f.name for f in fields(params)}
    values = {}
    for key, value in changes:
        if key not in names:
            raise ParameterError(f"{where}: unknown key {key}; allowed: {', '.join(sorted(names))}")
        if isinstance(value, str):
            match = _RELATIVE.fullmatch(value)
            if match is None:
                raise ParameterError(
                    f'{where}: {key} = {value!r}: must be a number or a change like "+20%"'
                )
            values[key] = getattr(params, key) * (1.0 + float(match.group(1)) / 100.0)
        elif key == "poles":
            values[key] = value
        elif is_number(value):
            values[key] = float(value)
        else:
            raise ParameterError(
                f'{where}: {key} = {value!r}: must be a finite number or a change like "+20%"'
            )
    try:
        return replace(params, **values)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Scenario:
    """Everything a closed-loop run needs (SI units; duration in s)."""

    name: str
    machine: MachineParams
    bus: BusParams
    speed: SpeedProfile
    load: LoadProfile
    duration: float
    model: str = "averaged"
    controller: str = "nmpc"
    description: str = ""
    dead_time: float = 0.0
    device_drop: float = 0.0
    device_resistance: float = 0.0
    nmpc: NmpcParams = field(default_factory=NmpcParams)
    current_loop: CurrentLoopParams = field(default_factory=CurrentLoopParams)
    pi: PiParams = field(default_factory=PiParams)
    plant_machine_changes: ParameterChanges = ()
    plant_bus_changes: ParameterChanges = ()
    plant_temperature: TemperatureParams | None = None
    plant_saturation: Magnetics | None = None
    sensors: SensorParams = field(default_factory=SensorParams)
    load_measured: bool = True
    load_observer: LoadObserverParams = field(default_factory=LoadObserverParams)
    initial_state: str = "steady"
    initial_v_dc: float | None = None
    protection: ProtectionParams = field(default_factory=ProtectionParams)
    requirements: Requirements = field(default_factory=Requirements)

    @property
    def plant_machine(self) -> MachineParams:
        """The machine the plant is: ``machine`` with ``plant_machine_changes`` applied.

        Every controller is designed from ``machine`` (what it believes). With
        ``plant_temperature`` (``[plant.temperature]``), that machine is taken as the
        machine at 20 °C and its λ_m and r_s are those at the temperatures given."""
        machine = apply_changes(self.machine, self.plant_machine_changes, "[plant.machine]")
        if self.plant_temperature is not None:
            machine = machine_at(machine, self.plant_temperature)
        return machine

    @property
    def plant_magnetics(self) -> Magnetics | None:
        """The saturated plant's magnetics: ``plant_saturation`` (its data at 20 °C) with
        the no-load flux ψ_f at the magnets' temperature of ``[plant.temperature]`` (the
        remanence law λ_m follows on the linear plant; a flux map is shifted along i_d to
        it, ``FluxMap.with_no_load_flux``); None without saturation."""
        sat, temperature = self.plant_saturation, self.plant_temperature
        if sat is None or temperature is None:
            return sat
        assert isinstance(temperature.magnet_C, float | int)  # a profile is refused
        psi_f = magnet_flux(sat.psi_f, temperature.magnet_C, temperature.alpha_Br_per_K)
        if isinstance(sat, FluxMap):
            return sat if psi_f == sat.psi_f else sat.with_no_load_flux(psi_f)
        return replace(sat, psi_f=psi_f)

    def _check_saturation(self) -> None:
        """[plant.saturation] is the plant's magnetics: not with what would change the
        same quantities another way; constant temperatures move its ψ_f and r_s."""
        magnetic = sorted({k for k, _ in self.plant_machine_changes} & {"L_d", "L_q", "lambda_m"})
        if magnetic:
            what = ", ".join(f"[plant.machine] {k}" for k in magnetic)
            raise ParameterError(
                f"[plant.saturation] with {what}: the saturation model's parameters are the "
                "plant's magnetics; set them there (docs/saturation.md)"
            )
        if self.plant_temperature is not None and self.plant_temperature.is_profile:
            raise ParameterError(
                "[plant.saturation] with a [plant.temperature] profile: the saturated plant "
                "takes constant temperatures (docs/saturation.md)"
            )
        magnetics = self.plant_magnetics
        if isinstance(magnetics, FluxMap):
            magnetics.check_covers(self.plant_machine.i_peak)

    @property
    def plant_bus(self) -> BusParams:
        """The bus the plant is: ``bus`` with ``plant_bus_changes`` applied."""
        return apply_changes(self.bus, self.plant_bus_changes, "[plant.bus]")

    def __post_init__(self) -> None:
        self.plant_machine, self.plant_bus  # noqa: B018  (validates the changes)
        if not _SAFE_NAME.fullmatch(self.name):
            raise ParameterError(
                f"name = {self.name!r}: must be letters, digits, '.', '_' or '-' (it names "
                "the result folder), not starting with '.'"
            )
        if self.model not in MODELS:
            raise ParameterError(f"model = {self.model!r}: must be one of {', '.join(MODELS)}")
        T_o, T_i = self.nmpc.T_s, self.current_loop.T_s
        quotient = T_o / T_i
        ratio = round(quotient) if quotient < MAX_PERIOD_RATIO else 0
        if not 1 <= ratio < MAX_PERIOD_RATIO or abs(ratio * T_i - T_o) > 1e-9 * T_o:
            raise ParameterError(
                f"[nmpc] T_s = {T_o:g} s: must be a whole multiple of [current_loop] "
                f"T_s = {T_i:g} s (the outer loop runs every n-th inner sample, "
                f"n < {MAX_PERIOD_RATIO})"
            )
        longest = MAX_DURATION_S[self.model]
        if not (is_number(self.duration) and T_o <= self.duration <= longest):
            raise ParameterError(
                f"duration_s = {self.duration!r}: must be in [{T_o:g}, {longest:g}] s on the "
                f"{self.model} model (at least one outer period; longer runs: split them)"
            )
        if not 0.0 <= self.dead_time < 0.25 * self.current_loop.T_s:
            raise ParameterError(f"dead_time_s = {self.dead_time!r}: must be in [0, T_s/4) (s)")
        if self.dead_time and self.model != "switching":
            raise ParameterError(
                f"dead_time_s = {self.dead_time:g}: does nothing on the {self.model} model "
                '(only the switching model has a dead time); remove it or use model = "switching"'
            )
        for key, value in (
            ("device_drop_V", self.device_drop),
            ("device_resistance_ohm", self.device_resistance),
        ):
            if not value >= 0.0:  # NaN too
                raise ParameterError(f"{key} = {value!r}: must be ≥ 0")
            if value and self.model != "switching":
                raise ParameterError(
                    f"{key} = {value:g}: does nothing on the {self.model} model (only the "
                    'switching model has devices); remove it or use model = "switching"'
                )
        if self.plant_saturation is not None:
            self._check_saturation()
        profile = self.plant_temperature is not None and self.plant_temperature.is_profile
        if profile and self.model != "averaged":
            raise ParameterError(
                f"[plant.temperature] with a profile: only the averaged model follows one "
                f'(model = "{self.model}"); give constant temperatures there'
            )
        if self.current_loop.dead_time_comp_s and self.model != "switching":
            raise ParameterError(
                f"[current_loop] dead_time_comp_s = {self.current_loop.dead_time_comp_s:g}: "
                f"the {self.model} model has no dead time to compensate (the compensation "
                'would be an error of its own); remove it or use model = "switching"'
            )
        if self.current_loop.device_drop_comp_V and self.model != "switching":
            raise ParameterError(
                f"[current_loop] device_drop_comp_V = {self.current_loop.device_drop_comp_V:g}"
                f": the {self.model} model has no devices to compensate; remove it or use "
                'model = "switching"'
            )
        adapt = "[nmpc] adapt" if self.nmpc.adapt else "[pi] adapt" if self.pi.adapt else ""
        if adapt and self.dead_time and not self.current_loop.dead_time_comp_s:
            raise ParameterError(
                f"{adapt} = true with dead_time_s = {self.dead_time:g}: the flux estimator "
                "takes the dead time's error off the applied duty as the current loop's "
                "compensation models it, and there is none; set [current_loop] "
                "dead_time_comp_s (docs/saturation.md)"
            )
        top = max(n for _, n in self.speed.points)
        if top > self.machine.n_max_rpm:
            raise ParameterError(
                f"[speed] {top:g} rpm: above the machine's n_max_rpm = {self.machine.n_max_rpm:g}"
            )
        if self.controller not in OUTER_CONTROLLERS:
            raise ParameterError(
                f"controller = {self.controller!r}: must be one of {', '.join(OUTER_CONTROLLERS)}"
            )
        if not isinstance(self.load_measured, bool):
            raise ParameterError(f"load_measured = {self.load_measured!r}: must be true or false")
        if self.initial_state not in INITIAL_STATES:
            raise ParameterError(
                f"initial_state = {self.initial_state!r}: must be one of "
                f"{', '.join(INITIAL_STATES)}"
            )
        v0 = self.initial_v_dc
        if v0 is not None and (self.initial_state != "discharged" or not is_number(v0)):
            raise ParameterError(
                f"initial_v_dc = {v0!r}: a finite voltage (V), only with "
                'initial_state = "discharged"'
            )
        if v0 is not None and not 0 < v0 < V_CEILING_FRACTION * self.bus.v_max:
            raise ParameterError(
                f"initial_v_dc = {v0!r}: must be in (0, {V_CEILING_FRACTION * self.bus.v_max:g}) V"
            )

    @property
    def start_v_dc(self) -> float | None:
        """The bus voltage a discharged start begins from (V), None for a steady start.

        Default: the diode bridge's natural voltage at the first speed, the peak
        line-to-line back-EMF √3 ω_r λ_m of the plant's machine (no load current).
        """
        if self.initial_state == "steady":
            return None
        if self.initial_v_dc is not None:
            return self.initial_v_dc
        m = self.plant_machine
        return math.sqrt(3.0) * m.omega_r(self.speed.rpm(0.0)) * m.lambda_m

    def with_options(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (e.g. model, duration, controller)."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


def _load_segment(entry: Any, bus: BusParams, where: str) -> tuple[float, Load]:
    if not isinstance(entry, dict):
        raise ParameterError(f"{where}: must be a table")
    entry = dict(entry)
    t = _number(entry.pop("t_s", None), "t_s", where, "(s)")
    kind = entry.pop("type", None)
    if not isinstance(kind, str) or kind not in LOAD_KEYS:
        raise ParameterError(f"{where}: type = {kind!r}: must be one of {', '.join(LOAD_KEYS)}")
    unknown = sorted(set(entry) - set(LOAD_KEYS[kind]))
    if unknown:
        raise ParameterError(
            f"{where}: unknown key(s) {', '.join(unknown)} for type {kind}; allowed: "
            f"{', '.join(('t_s', 'type', *LOAD_KEYS[kind]))}"
        )
    values = {key: _number(value, key, where) for key, value in entry.items()}
    if kind == "resistive":
        if "resistance_ohm" not in values:
            raise ParameterError(f"{where}: missing key resistance_ohm")
        return t, ResistiveLoad(values["resistance_ohm"])
    if kind == "constant_current":
        if "current_A" not in values:
            raise ParameterError(f"{where}: missing key current_A")
        return t, ConstantCurrentLoad(values["current_A"])
    if ("power_kw" in values) == ("bus_power_kw" in values):
        raise ParameterError(f"{where}: give exactly one of power_kw, bus_power_kw")
    knee: dict[str, Any] = {"v_knee": values["v_knee_V"]} if "v_knee_V" in values else {}
    if "uvlo_hysteresis_V" in values and "uvlo_V" not in values:
        raise ParameterError(f"{where}: uvlo_hysteresis_V needs uvlo_V (the lockout level)")
    if "uvlo_V" in values:
        knee["uvlo_V"] = values["uvlo_V"]
    if "uvlo_hysteresis_V" in values:
        knee["uvlo_hysteresis_V"] = values["uvlo_hysteresis_V"]
    if any(k.startswith("filter_") for k in values):  # an LC input filter (stability)
        if not {"filter_L_uH", "filter_C_uF"} <= set(values):
            raise ParameterError(f"{where}: an input filter needs filter_L_uH and filter_C_uF")
        try:
            knee["input_filter"] = LcInputFilter(
                1e-6 * values["filter_L_uH"],
                1e-6 * values["filter_C_uF"],
                values.get("filter_R_ohm", 0.0),
            )
        except ParameterError as exc:
            raise ParameterError(f"{where}: {exc}") from None
    if "power_kw" in values:
        return t, ConstantPowerLoad(1e3 * values["power_kw"], **knee)
    return t, ConstantPowerLoad.from_bus_power(1e3 * values["bus_power_kw"], bus, **knee)


def _chopper(table: Any, where: str) -> BrakeChopper | None:
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: must be a table")
    unknown = sorted(set(table) - set(CHOPPER_KEYS))
    if unknown:
        raise ParameterError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(CHOPPER_KEYS)}"
        )
    for key in CHOPPER_KEYS[:2]:
        if key not in table:
            raise ParameterError(f"{where}: missing key {key}")
    values = {key: _number(value, key, where) for key, value in table.items()}
    try:
        return BrakeChopper(**values)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None


def _speed(table: Any, where: str) -> SpeedProfile:
    if not isinstance(table, dict) or len(table) != 1 or not {"speed_rpm", "points"} & set(table):
        raise ParameterError(f"{where}: give either speed_rpm = N or points = [[t_s, rpm], ...]")
    if "speed_rpm" in table:
        return SpeedProfile(((0.0, _number(table["speed_rpm"], "speed_rpm", where)),))
    pts = table["points"]
    shape_ok = isinstance(pts, list) and all(isinstance(p, list) and len(p) == 2 for p in pts)
    if not shape_ok or not all(is_number(x) for p in pts for x in p):
        raise ParameterError(f"{where}: points = {pts!r}: must be [[t_s, rpm], ...] of numbers")
    return SpeedProfile(tuple((float(t), float(n)) for t, n in pts))


def _number(value: Any, key: str, where: str, unit: str = "") -> float:
    """``value`` as a float; anything but a finite int or float is an error."""
    if not is_number(value):
        raise ParameterError(
            f"{where}: {key} = {value!r}: must be a finite number{unit and ' ' + unit}"
        )
    return float(value)


def _tuning(cls: type, data: dict, key: str, where: str) -> Any:
    table = data.get(key, {})
    if isinstance(table, dict):  # TOML arrays arrive as lists; parameter fields are tuples
        table = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    return from_table(cls, table, f"{where} [{key}]")


def _changes(data: dict, table: str, where: str) -> ParameterChanges:
    """The (key, value) pairs of ``[plant.<table>]``; checked by ``apply_changes``."""
    plant = data.get("plant", {})
    if not isinstance(plant, dict) or set(plant) - {"machine", "bus", "temperature", "saturation"}:
        raise ParameterError(
            f"{where}: [plant] holds only [plant.machine], [plant.bus], [plant.temperature] "
            "and [plant.saturation]"
        )
    changes = plant.get(table, {})
    if not isinstance(changes, dict):
        raise ParameterError(f"{where}: [plant.{table}] must be a table")
    return tuple(changes.items())


def _plant_temperature(data: dict, where: str) -> TemperatureParams | None:
    """``[plant.temperature]`` (docs/saturation.md), or None without it."""
    table = data.get("plant", {}).get("temperature")
    if table is None:
        return None
    return from_table(TemperatureParams, table, f"{where} [plant.temperature]")


def _plant_saturation(data: dict, where: str, folder: Path | None) -> Magnetics | None:
    """``[plant.saturation]`` (docs/saturation.md), or None without it: the algebraic
    model's parameters, or ``flux_map`` (a file relative to the scenario's ``folder``)."""
    table = data.get("plant", {}).get("saturation")
    if table is None:
        return None
    where = f"{where} [plant.saturation]"
    known = scenario_keys()["plant.saturation"]
    unknown = sorted(set(table) - set(known)) if isinstance(table, dict) else []
    if unknown:
        allowed = ", ".join(sorted(known))
        raise ParameterError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {allowed}")
    if not isinstance(table, dict) or "flux_map" not in table:
        return from_table(SaturationParams, table, where)
    others = sorted(set(table) - {"flux_map"})
    if others:
        raise ParameterError(
            f"{where}: flux_map with {', '.join(others)}: a map replaces the algebraic "
            "model's parameters; give one or the other"
        )
    name = table["flux_map"]
    if not isinstance(name, str) or not name:
        raise ParameterError(f"{where}: flux_map = {name!r}: must be a file name (a string)")
    path = Path(name).expanduser()
    if not path.is_absolute() and folder is not None:
        path = folder / path
    return read_flux_map(path)


def load_scenario(source: str | Path) -> Scenario:
    """A shipped scenario by name ("case1", "case2", "faults/<name>", "limits/<name>") or
    a TOML file."""
    if str(source) in (*SHIPPED, *shipped_faults(), *shipped_limit_cases()):
        text_file = resources.files("pmsg_nmpc.sim.scenarios") / f"{source}.toml"
        with resources.as_file(text_file) as path:
            return _scenario_from(read_toml(path), str(source), folder=path.parent)
    path = Path(source)
    if path.suffix != ".toml" and not path.exists():
        raise ParameterError(
            f"scenario {source!r}: not a shipped scenario ({', '.join(SHIPPED)}, "
            "faults/<name>: pmsg-nmpc faults) nor a file"
        )
    return _scenario_from(read_toml(path), str(path), folder=path.parent)


def _scenario_from(data: dict, where: str, folder: Path | None = None) -> Scenario:
    known = scenario_keys()[""]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ParameterError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(known)}"
        )
    _refuse_misplaced_keys(data, where)
    for (table, key), reason in SET_BY_THE_RUN.items():
        if isinstance(data.get(table), dict) and key in data[table]:
            raise ParameterError(f"{where}: [{table}] {key}: does nothing ({reason}); remove it")
    if "load_observer" in data and data.get("load_measured", True) is True:
        raise ParameterError(
            f"{where}: [load_observer] does nothing while the load is measured; remove it "
            "or set load_measured = false (before the first table)"
        )
    for key in ("machine", "speed", "load", "duration_s"):
        if key not in data:
            raise ParameterError(
                f"{where}: missing [{key}]"
                if key != "duration_s"
                else f"{where}: missing duration_s"
            )
    machine = from_table(MachineParams, data["machine"], f"{where} [machine]")
    bus_table, chopper = data.get("bus", {}), None
    if isinstance(bus_table, dict):  # [bus] holds BusParams and the [bus.chopper] table
        unknown = sorted(set(bus_table) - set(scenario_keys()["bus"]))
        if unknown:
            raise ParameterError(
                f"{where} [bus]: unknown key(s) {', '.join(unknown)}; allowed: "
                f"{', '.join(sorted(scenario_keys()['bus']))}"
            )
        bus_table = dict(bus_table)
        chopper = _chopper(bus_table.pop("chopper", None), f"{where} [bus.chopper]")
    bus = from_table(BusParams, bus_table, f"{where} [bus]")
    loads = data["load"]
    if not isinstance(loads, list) or not loads:
        raise ParameterError(f"{where}: [[load]] must be one or more tables")
    segments = tuple(
        _load_segment(e, bus, f"{where} [[load]] #{k + 1}") for k, e in enumerate(loads)
    )
    try:
        load = LoadProfile(segments, chopper)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None
    duration = _number(data["duration_s"], "duration_s", where, "(s)")
    for key in ("name", "description", "model", "controller", "initial_state"):
        if key in data and not isinstance(data[key], str):
            raise ParameterError(f"{where}: {key} = {data[key]!r}: must be a string")
    try:
        scenario = Scenario(
            name=data.get("name", re.sub(r"[^A-Za-z0-9._-]", "_", Path(where).stem).lstrip(".")),
            description=data.get("description", ""),
            machine=machine,
            bus=bus,
            speed=_speed(data["speed"], f"{where} [speed]"),
            load=load,
            duration=duration,
            model=data.get("model", "averaged"),
            controller=data.get("controller", "nmpc"),
            dead_time=_number(data.get("dead_time_s", 0.0), "dead_time_s", where),
            device_drop=_number(data.get("device_drop_V", 0.0), "device_drop_V", where),
            device_resistance=_number(
                data.get("device_resistance_ohm", 0.0), "device_resistance_ohm", where
            ),
            nmpc=_tuning(NmpcParams, data, "nmpc", where),
            current_loop=_tuning(CurrentLoopParams, data, "current_loop", where),
            pi=_tuning(PiParams, data, "pi", where),
            plant_machine_changes=_changes(data, "machine", where),
            plant_bus_changes=_changes(data, "bus", where),
            plant_temperature=_plant_temperature(data, where),
            plant_saturation=_plant_saturation(data, where, folder),
            sensors=SensorParams.from_table(data.get("sensors", {}), f"{where} [sensors]"),
            load_measured=data.get("load_measured", True),
            load_observer=_tuning(LoadObserverParams, data, "load_observer", where),
            initial_state=data.get("initial_state", "steady"),
            initial_v_dc=data.get("initial_v_dc"),
            protection=_tuning(ProtectionParams, data, "protection", where),
            requirements=_tuning(Requirements, data, "requirements", where),
        )
    except ParameterError as exc:
        msg = str(exc)
        raise ParameterError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    for line in plant_mismatch_warnings(scenario):
        logger.warning(f"{where}: {line}")
    return scenario


def _refuse_misplaced_keys(data: dict, where: str) -> None:
    """A top-level key inside a table is an error that says where it belongs: in TOML
    every key after a ``[table]`` header belongs to that table."""
    allowed = scenario_keys()

    def walk(node: Any, path: tuple[str, ...], label: str) -> None:
        if isinstance(node, list):
            for k, item in enumerate(node):
                walk(item, path, f"[[{'.'.join(path)}]] #{k + 1}")
        elif isinstance(node, dict):
            channel = len(path) == 2 and path[0] == "sensors"
            table = "sensors.<channel>" if channel else ".".join(path)
            for key in TOP_LEVEL_KEYS:
                if key in node and key not in allowed.get(table, ()):
                    raise ParameterError(
                        f"{where}: {label}: {key} is a top-level key: write it before the "
                        "first table (in TOML a key after a [table] header belongs to that "
                        "table)"
                    )
            for key, value in node.items():
                walk(value, (*path, key), f"[{'.'.join((*path, key))}]")

    for key, value in data.items():
        if key not in TOP_LEVEL_KEYS:
            walk(value, (key,), f"[{key}]")


def plant_mismatch_warnings(scenario: Scenario) -> list[str]:
    """One line per plant parameter more than ``PLANT_FACTOR_WARNING`` times the value
    the controllers are designed from (or less than its inverse), naming both."""
    lines = []
    pairs = (
        ("machine", scenario.machine, scenario.plant_machine, scenario.plant_machine_changes),
        ("bus", scenario.bus, scenario.plant_bus, scenario.plant_bus_changes),
    )
    for table, model, plant, changes in pairs:
        for key, given in changes:
            ours, theirs = float(getattr(model, key)), float(getattr(plant, key))
            if ours == 0.0 or theirs == 0.0:
                continue  # e.g. r_s = 0: no ratio
            factor = max(theirs / ours, ours / theirs)
            if factor > PLANT_FACTOR_WARNING:
                hint = (
                    f'; a relative change is written as a string, e.g. {key} = "+20%"'
                    if not isinstance(given, str)
                    else ""
                )
                lines.append(
                    f"[plant.{table}] {key} = {theirs:g} differs from the controllers' "
                    f"[{table}] {key} = {ours:g} by a factor of {factor:.3g} (more than "
                    f"{PLANT_FACTOR_WARNING:g}){hint}"
                )
    return lines
