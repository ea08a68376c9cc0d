"""What a DC microgrid is: its nodes, cables, units (generators and batteries), loads,
sharing law and events, and the ``[[unit]]`` scenario file that describes it.

A grid scenario is a TOML file with a ``[grid]`` table and ``[[unit]]`` tables
(docs/microgrid.md lists every key):

- top level: ``name``, ``description``, ``duration_s``;
- ``[grid]``: ``v_ref``, ``v_min``, ``v_max`` (V, every node's reference and bounds),
  ``sharing`` ("droop" or "coordinated"), ``restoration`` (true: the secondary
  restoration of the bus voltage), ``restoration_rate_per_s`` (its integral gain, 1/s),
  ``pilot_node`` (the node it restores), ``droop_filter_s`` (the time constant of each
  generator's power filter), ``preroll_s`` (the whole grid's pre-roll before t = 0);
- ``[[node]]``: ``name``, ``C`` (F), ``R`` (Ω, bleeder; absent: none), ``damper_R_ohm``
  and ``damper_C`` (an RC damper across the node; absent: none). Every generator
  has its own node, its DC link, named after the unit, with the unit's ``[bus]`` C and R;
- ``[[cable]]``: ``name``, ``from``, ``to`` (nodes), ``R_ohm``, ``L_H``;
- ``[[unit]]`` with ``type = "generator"``: ``name``, ``controller``, ``model``,
  ``rating_kw`` (its share of the load is its rating over the sum of the ratings in
  service), ``droop_V_per_kW``, ``trip_below_rpm`` (its underspeed trip: a collapsing
  speed opens its breaker), and the sub-tables of a one-generator scenario
  (``[unit.machine]``, ``[unit.bus]``, ``[unit.speed]``, ``[unit.nmpc]``, ...) read by the
  scenario parser (``sim.scenario``); or ``type = "battery"``: ``name``, ``node`` and the
  fields of ``BatteryParams``;
- ``[[load]]``: ``name``, ``node`` and ``[[load.segment]]`` tables, each a scenario's
  ``[[load]]`` segment (``t_s``, ``type``, ...);
- ``[[event]]``: ``t_s`` and ``type`` "trip" (``unit``: a generator's protection trips
  it and its breaker opens; a battery's converter stops) or "cable_open" (``cable``: the
  cable's breaker opens, which may split the bus);
- ``[requirements]``: of a scenario's ``[requirements]``, ``GRID_REQUIREMENTS``, applied
  to every node and unit.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.params import BusParams, from_table, is_number, read_toml
from pmsg_nmpc.plant.loads import Load, LoadProfile
from pmsg_nmpc.sim.loop import PREROLL_FULL_S
from pmsg_nmpc.sim.requirements import Requirements
from pmsg_nmpc.sim.scenario import Scenario, _load_segment, _scenario_from

SHARING = ("droop", "coordinated")
_SAFE_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")
TOP_KEYS = (
    "name", "description", "duration_s", "grid", "node", "cable", "unit", "load", "event",
    "requirements",
)  # fmt: skip


@dataclass(frozen=True)
class GridParams:
    """The grid's reference, bounds and sharing law.

    Parameters
    ----------
    v_ref, v_min, v_max : float
        Reference and bounds of every node's voltage (V).
    sharing : str
        "droop": every generator's voltage reference droops with its power, and its
        outer controller gets its own measured output current; "coordinated": the same
        droop, and every generator's outer controller (the NMPC) predicts with its
        share of the grid's whole load, measured at the loads and sent to every unit.
    restoration : bool
        Secondary restoration: one integrator raises every generator's reference until
        the pilot node is back at v_ref (the shares are kept).
    restoration_rate_per_s : float
        Its integral gain (V/s per V of error, 1/s).
    pilot_node : str
        The node the restoration brings back to v_ref ("" : the first load's node).
    droop_filter_s : float
        Time constant of each generator's measured-power filter (s).
    preroll_s : float
        The whole grid's closed-loop pre-roll before t = 0 (s), after each generator's
        reduced-model pre-roll; a one-generator grid uses the simulator's (10 ms).
    """

    v_ref: float = 540.0
    v_min: float = 420.0
    v_max: float = 670.0
    sharing: str = "droop"
    restoration: bool = False
    restoration_rate_per_s: float = 100.0
    pilot_node: str = ""
    droop_filter_s: float = 1e-3
    preroll_s: float = 0.1

    def __post_init__(self) -> None:
        BusParams(v_ref=self.v_ref, v_min=self.v_min, v_max=self.v_max)
        if self.sharing not in SHARING:
            raise ParameterError(f"sharing = {self.sharing!r}: must be one of {SHARING}")
        if not isinstance(self.restoration, bool):
            raise ParameterError(f"restoration = {self.restoration!r}: must be true or false")
        for key in ("restoration_rate_per_s", "droop_filter_s", "preroll_s"):
            value = getattr(self, key)
            if not (is_number(value) and value > 0):
                raise ParameterError(f"{key} = {value!r}: must be a positive number")


@dataclass(frozen=True)
class Node:
    """A bus node: capacitor ``C`` (F), bleeder ``R`` (Ω, math.inf: none) and an optional
    RC damper across it, ``damper_R`` (Ω) in series with ``damper_C`` (F; 0: none), the
    usual damping of a DC bus's cable–capacitor resonances."""

    name: str
    C: float
    R: float = math.inf
    damper_R: float = 1.0
    damper_C: float = 0.0

    def __post_init__(self) -> None:
        ok = is_number(self.damper_R) and self.damper_R > 0 and is_number(self.damper_C)
        if not (ok and self.damper_C >= 0):
            raise ParameterError(f"node {self.name}: damper_R_ohm > 0, damper_C ≥ 0 needed")
        if not (is_number(self.C) and self.C > 0):
            raise ParameterError(f"node {self.name}: C = {self.C!r}: must be positive (F)")
        if not (math.isinf(self.R) and self.R > 0 or (is_number(self.R) and self.R > 0)):
            raise ParameterError(f"node {self.name}: R = {self.R!r}: must be positive (Ω)")


@dataclass(frozen=True)
class Cable:
    """A cable between two nodes: series ``R`` (Ω) and ``L`` (H), current from → to."""

    name: str
    node_from: str
    node_to: str
    R: float
    L: float

    def __post_init__(self) -> None:
        if not (is_number(self.R) and self.R >= 0 and is_number(self.L) and self.L > 0):
            raise ParameterError(
                f"cable {self.name}: R_ohm ≥ 0 and L_H > 0 needed, got {self.R!r}, {self.L!r}"
            )
        if self.node_from == self.node_to:
            raise ParameterError(f"cable {self.name}: from and to are the same node")


@dataclass(frozen=True)
class Generator:
    """A generator unit: a one-generator ``Scenario`` (its machine, speed profile,
    board, rectifier model, DC link), its ``rating`` (W), droop gain (V/W) and
    underspeed trip (rpm; 0: none)."""

    name: str
    scenario: Scenario
    rating: float
    droop: float = 0.0
    trip_below_rpm: float = 0.0

    @property
    def node(self) -> str:
        return self.name


@dataclass(frozen=True)
class BatteryParams:
    """A battery behind a bidirectional DC/DC converter (current-controlled).

    Equivalent circuit: open-circuit voltage linear in the state of charge,
    v_oc = v_empty_V + (v_full_V - v_empty_V) soc, behind ``r_int_ohm``. The converter
    is lossless and delivers to its node the current i_out, which follows its command
    with the converter current loop's time constant ``tau_s``.

    Law (the fast part of a load change): with e = v_ref - v_node, the command is
    ``k_fast_A_per_V`` (e - z), z the low-pass of e with ``handback_s`` (so a step of
    load is carried at once and handed back to the generators over ``handback_s``),
    plus ``k_support_A_per_V`` times e beyond ± ``support_band_V`` (the steady support
    when the generators cannot hold the bus), clipped to [-``i_charge_max_A``,
    ``i_discharge_max_A``] and to zero discharge below ``soc_min`` (zero charge above
    ``soc_max``).
    """

    capacity_Ah: float = 20.0
    soc0: float = 0.8
    soc_min: float = 0.2
    soc_max: float = 0.95
    v_empty_V: float = 250.0
    v_full_V: float = 300.0
    r_int_ohm: float = 0.05
    tau_s: float = 2e-4
    i_discharge_max_A: float = 150.0
    i_charge_max_A: float = 50.0
    k_fast_A_per_V: float = 10.0
    handback_s: float = 0.02
    k_support_A_per_V: float = 20.0
    support_band_V: float = 20.0

    def __post_init__(self) -> None:
        for key in ("capacity_Ah", "v_empty_V", "v_full_V", "tau_s", "handback_s"):
            value = getattr(self, key)
            if not (is_number(value) and value > 0):
                raise ParameterError(f"{key} = {value!r}: must be a positive number")
        for key in ("r_int_ohm", "i_discharge_max_A", "i_charge_max_A", "k_fast_A_per_V"):
            value = getattr(self, key)
            if not (is_number(value) and value >= 0):
                raise ParameterError(f"{key} = {value!r}: must be a number ≥ 0")
        for key in ("k_support_A_per_V", "support_band_V"):
            value = getattr(self, key)
            if not (is_number(value) and value >= 0):
                raise ParameterError(f"{key} = {value!r}: must be a number ≥ 0")
        if not 0.0 <= self.soc_min < self.soc_max <= 1.0:
            raise ParameterError("battery: need 0 ≤ soc_min < soc_max ≤ 1")
        if not (is_number(self.soc0) and 0.0 <= self.soc0 <= 1.0):
            raise ParameterError(f"soc0 = {self.soc0!r}: must be in [0, 1]")
        if self.v_full_V <= self.v_empty_V:
            raise ParameterError("battery: v_full_V must be above v_empty_V")


@dataclass(frozen=True)
class Battery:
    name: str
    node: str
    params: BatteryParams


@dataclass(frozen=True)
class GridLoad:
    """A load on a node, with its own schedule."""

    name: str
    node: str
    profile: LoadProfile


@dataclass(frozen=True)
class GridEvent:
    """At ``t_s``: "trip" (``target`` a unit) or "cable_open" (``target`` a cable)."""

    t_s: float
    kind: str
    target: str


@dataclass(frozen=True)
class Grid:
    """A DC microgrid scenario (SI units)."""

    name: str
    params: GridParams
    generators: tuple[Generator, ...]
    nodes: tuple[Node, ...] = ()
    cables: tuple[Cable, ...] = ()
    batteries: tuple[Battery, ...] = ()
    loads: tuple[GridLoad, ...] = ()
    events: tuple[GridEvent, ...] = ()
    duration: float = 0.1
    description: str = ""
    requirements: Requirements = field(default_factory=Requirements)

    def __post_init__(self) -> None:
        if not _SAFE_NAME.fullmatch(self.name):
            raise ParameterError(f"name = {self.name!r}: letters, digits, '.', '_', '-'")
        if not self.generators:
            raise ParameterError(f"grid {self.name}: needs at least one generator unit")
        names = self.node_names
        if len(set(names)) != len(names):
            raise ParameterError(f"grid {self.name}: node names {names} must be distinct")
        units = [g.name for g in self.generators] + [b.name for b in self.batteries]
        if len(set(units)) != len(units):
            raise ParameterError(f"grid {self.name}: unit names {units} must be distinct")
        cables = [c.name for c in self.cables]
        if len(set(cables)) != len(cables):
            raise ParameterError(f"grid {self.name}: cable names {cables} must be distinct")
        for c in self.cables:
            for end in (c.node_from, c.node_to):
                if end not in names:
                    raise ParameterError(f"cable {c.name}: unknown node {end!r}")
        attached: list[Battery | GridLoad] = [*self.batteries, *self.loads]
        for item in attached:
            if item.node not in names:
                raise ParameterError(f"{item.name}: unknown node {item.node!r}")
        for e in self.events:
            known = units if e.kind == "trip" else cables
            if e.target not in known:
                raise ParameterError(f"event at {e.t_s} s: unknown {e.kind} target {e.target!r}")
        pilot = self.params.pilot_node
        if pilot and pilot not in names:
            raise ParameterError(f"pilot_node = {pilot!r}: not a node")
        if not (is_number(self.duration) and 0 < self.duration <= 60.0):
            raise ParameterError(f"duration_s = {self.duration!r}: must be in (0, 60] s")
        T_s = {g.scenario.current_loop.T_s for g in self.generators}
        if len(T_s) != 1:
            raise ParameterError("every generator's board must sample at the same T_s")
        for g in self.generators:
            _check_switching(g.scenario, f"unit {g.name}")
            if g.scenario.model == "switching" and any(b.node == g.node for b in self.batteries):
                raise ParameterError(
                    f"unit {g.name}: a battery on the DC link of a switching generator is not "
                    "coupled (put it on a node of the grid)"
                )

    @property
    def node_names(self) -> tuple[str, ...]:
        """Generator nodes first (in unit order), then the other nodes."""
        return (*(g.node for g in self.generators), *(n.name for n in self.nodes))

    @property
    def T_s(self) -> float:
        return self.generators[0].scenario.current_loop.T_s

    @property
    def pilot(self) -> str:
        if self.params.pilot_node:
            return self.params.pilot_node
        return self.loads[0].node if self.loads else self.generators[0].node

    @property
    def event_times(self) -> tuple[float, ...]:
        """Every time something changes: load segments and events (s), sorted."""
        times = {e.t_s for e in self.events}
        for load in self.loads:
            times.update(load.profile.event_times)
        return tuple(sorted(t for t in times if t < self.duration))

    def with_options(self, **changes: Any) -> Grid:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def with_model(self, model: str | None) -> Grid:
        """Every generator with the rectifier model ``model`` ("averaged" or
        "switching"; None: as the file says)."""
        if model is None:
            return self
        if model not in ("averaged", "switching"):
            raise ParameterError(f"--model {model}: must be averaged or switching")
        gens = tuple(
            replace(g, scenario=g.scenario.with_options(model=model)) for g in self.generators
        )
        return replace(self, generators=gens)


def grid_from_scenario(scenario: Scenario) -> Grid:
    """Today's one-generator scenario as a grid: one generator unit, its DC link the one
    node, the scenario's load on it, no cable, no droop."""
    bus = scenario.bus
    unit = Generator(scenario.name, scenario, rating=scenario.machine.p_max)
    return Grid(
        name=scenario.name,
        params=GridParams(
            v_ref=bus.v_ref, v_min=bus.v_min, v_max=bus.v_max, preroll_s=PREROLL_FULL_S
        ),
        generators=(unit,),
        loads=(GridLoad("load", unit.node, scenario.load),),
        duration=scenario.duration,
        description=scenario.description,
        requirements=scenario.requirements,
    )


# ------------------------------------------------------------------ the scenario file


def is_grid_source(source: str | Path) -> bool:
    """True when ``source`` names a shipped grid scenario or a TOML file with [[unit]]."""
    if str(source) in shipped_grids():
        return True
    path = Path(source)
    if path.suffix != ".toml" or not path.is_file():
        return False
    try:
        return "unit" in read_toml(path)
    except ParameterError:
        return False


def shipped_grids() -> tuple[str, ...]:
    """Names of the shipped grid scenarios, ``microgrid/<name>``."""
    folder = resources.files("pmsg_nmpc.sim.scenarios") / "microgrid"
    if not folder.is_dir():
        return ()
    return tuple(
        sorted(f"microgrid/{f.name[:-5]}" for f in folder.iterdir() if f.name.endswith(".toml"))
    )


def load_grid(source: str | Path) -> Grid:
    """A shipped grid scenario ("microgrid/<name>") or a grid TOML file."""
    if str(source) in shipped_grids():
        text_file = resources.files("pmsg_nmpc.sim.scenarios") / f"{source}.toml"
        with resources.as_file(text_file) as path:
            return grid_from_table(read_toml(path), str(source), folder=path.parent)
    return grid_from_table(read_toml(Path(source)), str(source), folder=Path(source).parent)


def _table(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise ParameterError(f"{where}: must be a table")
    return dict(value)


def _list(data: dict, key: str, where: str) -> list:
    value = data.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ParameterError(f"{where}: [[{key}]] must be tables")
    return value


def _num(table: dict, key: str, where: str, default: float | None = None) -> float:
    value = table.get(key, default)
    if not is_number(value):
        raise ParameterError(f"{where}: {key} = {value!r}: must be a finite number")
    return float(value)


def _name(table: dict, where: str) -> str:
    name = table.get("name")
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name):
        raise ParameterError(f"{where}: name = {name!r}: letters, digits, '.', '_' or '-'")
    return name


def grid_from_table(data: dict, where: str, folder: Path | None = None) -> Grid:
    """The grid of a parsed ``[[unit]]`` scenario file (``where`` names it in errors;
    ``folder``, the file's, is where a unit's relative file names are taken from)."""
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise ParameterError(f"{where}: unknown key(s) {', '.join(unknown)}")
    if "duration_s" not in data:
        raise ParameterError(f"{where}: missing duration_s")
    duration = _num(data, "duration_s", where)
    grid_table = _table(data.get("grid", {}), f"{where} [grid]")
    params = from_table(GridParams, grid_table, f"{where} [grid]")
    node_bus = BusParams(v_ref=params.v_ref, v_min=params.v_min, v_max=params.v_max)
    generators, batteries = [], []
    for k, entry in enumerate(_list(data, "unit", where)):
        w = f"{where} [[unit]] #{k + 1}"
        kind = entry.get("type")
        if kind == "generator":
            generators.append(_generator(entry, params, duration, w, folder))
        elif kind == "battery":
            entry = dict(entry)
            name, node = _name(entry, w), entry.pop("node", None)
            entry.pop("name"), entry.pop("type")
            if not isinstance(node, str):
                raise ParameterError(f"{w}: node = {node!r}: must name a node")
            batteries.append(Battery(name, node, from_table(BatteryParams, entry, w)))
        else:
            raise ParameterError(f'{w}: type = {kind!r}: must be "generator" or "battery"')
    nodes = []
    for k, entry in enumerate(_list(data, "node", where)):
        w = f"{where} [[node]] #{k + 1}"
        extra = sorted(set(entry) - {"name", "C", "R", "damper_R_ohm", "damper_C"})
        if extra:
            raise ParameterError(
                f"{w}: unknown key(s) {', '.join(extra)}; allowed: name, C, R, damper_R_ohm, "
                "damper_C"
            )
        r = _num(entry, "R", w) if "R" in entry else math.inf
        damper = (_num(entry, "damper_R_ohm", w, 1.0), _num(entry, "damper_C", w, 0.0))
        nodes.append(Node(_name(entry, w), _num(entry, "C", w), r, *damper))
    cables = []
    for k, entry in enumerate(_list(data, "cable", where)):
        w = f"{where} [[cable]] #{k + 1}"
        extra = sorted(set(entry) - {"name", "from", "to", "R_ohm", "L_H"})
        if extra:
            raise ParameterError(f"{w}: unknown key(s) {', '.join(extra)}")
        ends = entry.get("from"), entry.get("to")
        if not all(isinstance(e, str) for e in ends):
            raise ParameterError(f"{w}: from and to must name nodes")
        cables.append(
            Cable(_name(entry, w), str(ends[0]), str(ends[1]), _num(entry, "R_ohm", w),
                  _num(entry, "L_H", w))
        )  # fmt: skip
    buses = {g.node: g.scenario.bus for g in generators}
    loads = []
    for k, entry in enumerate(_list(data, "load", where)):
        w = f"{where} [[load]] #{k + 1}"
        extra = sorted(set(entry) - {"name", "node", "segment"})
        if extra:
            raise ParameterError(f"{w}: unknown key(s) {', '.join(extra)}")
        node = entry.get("node")
        if not isinstance(node, str):
            raise ParameterError(f"{w}: node = {node!r}: must name a node")
        bus = buses.get(node, node_bus)
        segments = _list(entry, "segment", w)
        if not segments:
            raise ParameterError(f"{w}: needs [[load.segment]] tables")
        parsed: list[tuple[float, Load]] = [
            _load_segment(s, bus, f"{w} [[load.segment]] #{j + 1}") for j, s in enumerate(segments)
        ]
        try:
            profile = LoadProfile(tuple(parsed))
        except ParameterError as exc:
            raise ParameterError(f"{w}: {exc}") from None
        loads.append(GridLoad(_name(entry, w), node, profile))
    events = []
    for k, entry in enumerate(_list(data, "event", where)):
        w = f"{where} [[event]] #{k + 1}"
        kind = entry.get("type")
        key = {"trip": "unit", "cable_open": "cable"}.get(str(kind))
        if key is None or set(entry) != {"t_s", "type", key}:
            raise ParameterError(
                f'{w}: needs t_s and type = "trip" (with unit) or "cable_open" (with cable)'
            )
        t_event = _num(entry, "t_s", w)
        if t_event < 0:
            raise ParameterError(f"{w}: t_s = {t_event!r}: must be ≥ 0 (s)")
        events.append(GridEvent(t_event, str(kind), str(entry[key])))
    requirements = from_table(Requirements, _requirements(data), f"{where} [requirements]")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ParameterError(f"{where}: {key} must be a string")
    return Grid(
        name=data.get("name", re.sub(r"[^A-Za-z0-9._-]", "_", Path(where).stem)),
        description=data.get("description", ""),
        params=params,
        generators=tuple(generators),
        nodes=tuple(nodes),
        cables=tuple(cables),
        batteries=tuple(batteries),
        loads=tuple(loads),
        events=tuple(sorted(events, key=lambda e: e.t_s)),
        duration=duration,
        requirements=requirements,
    )


# The [requirements] a grid checks, per node and unit (metrics.grid_checks); the others
# (the transient envelope, ripple, regulation, an expected trip cause) are refused.
GRID_REQUIREMENTS = (
    "bus_bounds", "v_dc_min_V", "v_dc_max_V", "settling_time_ms", "current_max_factor",
    "trips_allowed",
)  # fmt: skip


def _requirements(data: dict) -> dict:
    table = data.get("requirements", {})
    if not isinstance(table, dict):
        return table
    unchecked = sorted(k for k in table if k not in GRID_REQUIREMENTS)
    known = {f.name for f in fields(Requirements)}
    if any(k in known for k in unchecked):
        raise ParameterError(
            f"[requirements] {', '.join(unchecked)}: not checked on a grid; a grid checks "
            f"{', '.join(GRID_REQUIREMENTS)}"
        )
    return {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}


def _check_switching(scenario: Scenario, where: str) -> None:
    """A generator's rectifier model: averaged, or the switching plant without the
    saturated machine (the grid's energy integrals of a switching unit are those of
    constant inductances). A dead-time compensation is the switching model's (the
    scenario parser refuses it on the averaged one); its unit samples inside the period
    (grid.switching)."""
    if scenario.model not in ("averaged", "switching"):
        raise ParameterError(f'{where}: model = "{scenario.model}": averaged or switching')
    if scenario.model == "switching" and scenario.plant_saturation is not None:
        raise ParameterError(
            f'{where}: model = "switching" with [plant.saturation]: not coupled to a grid '
            "(its energy integrals take constant inductances)"
        )


def _generator(
    entry: dict, grid: GridParams, duration: float, where: str, folder: Path | None
) -> Generator:
    """A generator unit: its own keys, the rest a one-generator scenario (its loads come
    from the grid: a placeholder load of zero current satisfies the scenario parser)."""
    entry = dict(entry)
    name = _name(entry, where)
    entry.pop("type")
    rating_kw = entry.pop("rating_kw", None)
    droop = _num(entry, "droop_V_per_kW", where, 0.0)
    entry.pop("droop_V_per_kW", None)
    underspeed = _num(entry, "trip_below_rpm", where, 0.0)
    entry.pop("trip_below_rpm", None)
    if underspeed < 0:
        raise ParameterError(f"{where}: trip_below_rpm must be ≥ 0")
    entry.pop("name")
    for key in ("load", "duration_s", "requirements", "initial_state", "initial_v_dc"):
        if key in entry:
            raise ParameterError(f"{where}: {key} belongs to the grid, not to a unit")
    bus = dict(_table(entry.get("bus", {}), f"{where} [bus]"))
    for key in ("v_ref", "v_min", "v_max"):
        bus.setdefault(key, getattr(grid, key))
    entry["bus"] = bus
    entry["duration_s"] = duration
    entry["load"] = [{"t_s": 0.0, "type": "constant_current", "current_A": 0.0}]
    scenario = _scenario_from({"name": name, **entry}, where, folder=folder)
    _check_switching(scenario, where)
    rating = 1e3 * _num({"r": rating_kw}, "r", where) if rating_kw is not None else None
    if rating is not None and rating <= 0:
        raise ParameterError(f"{where}: rating_kw must be positive")
    if droop < 0:
        raise ParameterError(f"{where}: droop_V_per_kW must be ≥ 0")
    return Generator(
        name,
        scenario,
        rating if rating is not None else scenario.machine.p_max,
        droop / 1e3,
        underspeed,
    )
