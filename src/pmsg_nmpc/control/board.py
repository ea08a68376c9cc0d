"""The drive-controller board: the whole controller as one object.

On a controller board the controller is one unit: every inner sample (T_s-i = 25 µs) it
takes the measurements and returns the duties, and it owns everything in between. So
does ``DriveController``:

    board.start(StartState(...))         # from an explicit start state
    out = board.step(measurement)        # every inner sample -> BoardOutput

It owns the multi-rate schedule (the outer controller every ``ratio``-th sample, the
speed held over each outer period), the protection and its restarts, the load observer
and its feed-forward, κ (the learnt voltage requirement), the current loop and the
outer controller (NMPC or a baseline). Everything it computes comes from its own model
(the machine and bus its designer believed in), never from the plant.

Order of operations in one sample, as in the exported C (``ctrl_step``):

1. protection on the measured phase currents and v_dc, then on the held speed and the
   angle being finite (a restart resets the other blocks and restarts the current loop
   from the duty that holds the measured currents in the board's model);
2. κ's sample (the duty applied over the interval that ended now);
3. on every ``ratio``-th sample the outer controller, with the measured or estimated
   load current, then the feed-forward latch;
4. the current loop with the outer references (plus the feed-forward);
5. the load observer's sample with the duty applied over the interval that starts now.

The duty a board returns at sample k is the one its PWM applies over [t_k, t_k+1]: with
``delay`` 1 (the computational delay of a real controller) it is the duty computed at
the sample before, held in the PWM's shadow register, which belongs to the board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Protocol

from pmsg_nmpc.control.outer import OuterController, OuterStats
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.plant.machine import steady_state_duty

if TYPE_CHECKING:
    from pmsg_nmpc.control.flux_estimator import Adaptation
    from pmsg_nmpc.control.load_observer import LoadFeedforward, LoadObserver
    from pmsg_nmpc.control.protection import Protection, Trip
    from pmsg_nmpc.control.voltage_scale import VoltageScale
    from pmsg_nmpc.params import BusParams, MachineParams
    from pmsg_nmpc.plant.sensors import Measurement


def outer_ratio(T_s_outer: float, T_s_inner: float) -> int:
    """Inner samples per outer period; ParameterError unless T_s_outer is a whole
    multiple of T_s_inner (the one place this is checked)."""
    ratio = round(T_s_outer / T_s_inner)
    if ratio < 1 or abs(ratio * T_s_inner - T_s_outer) > 1e-12:
        raise ParameterError(
            f"outer period {T_s_outer} s is not a whole multiple of the inner period {T_s_inner} s"
        )
    return ratio


@dataclass(frozen=True)
class StartState:
    """Where a board starts (SI units).

    ``t_s`` is the time of the first sample (s; the boards count samples from it, so trip
    times are in run time). ``i_dq`` (A) are the currents flowing and ``d_dq`` the duty
    the PWM applies now; ``i_ref`` (A) the references in force. With ``outer_warm`` the
    outer controller keeps the state it reached (its pre-roll, ``Board.preroll_outer``);
    otherwise it starts fresh. ``steady``: the bus is in steady state, so the load
    observer starts at the load current that holds it in the board's model; otherwise
    (a bus being pre-charged) at 0 A.
    """

    t_s: float
    v_dc: float
    i_dq: tuple[float, float] = (0.0, 0.0)
    d_dq: tuple[float, float] = (0.0, 0.0)
    i_ref: tuple[float, float] = (0.0, 0.0)
    outer_warm: bool = False
    steady: bool = False


class BoardOutput(NamedTuple):
    """What one sample of a board produced.

    ``d_dq``: the duty (d_d, d_q) the PWM applies over the interval that starts at this
    sample (with a one-sample delay, the one computed at the sample before).
    ``gates_on``: False after a trip (all switches off, duty 0).
    ``i_ref``: the current references in use at this sample (A, feed-forward included).
    ``i_load``: the load current the outer controller uses (A, measured or estimated).
    ``e_int``: the outer controller's integral state (V·s, NaN without one).
    ``outer``: the outer step's stats when one ran at this sample, else None.
    """

    d_dq: tuple[float, float]
    gates_on: bool
    i_ref: tuple[float, float]
    i_load: float
    e_int: float
    outer: OuterStats | None


# tuple.__new__ builds a NamedTuple in half the time of its constructor (≈ 0.2 µs saved
# per sample, measured); the fields are the same.
_new = tuple.__new__


class CurrentLoop(Protocol):
    """The inner dq current controller, called every inner sample: ``step`` returns the
    duty for the measured currents (A), v_dc (V), speed (rad/s) and references (A), and
    the angle (rad) the duty will be modulated at (for a dead-time compensation);
    ``reset`` restarts it from currents ``i_dq`` with duty ``d_dq`` being applied now;
    ``delay`` (0 or 1) is the samples between a measurement and its duty."""

    delay: int

    def reset(
        self, i_dq: tuple[float, float] = (0.0, 0.0), d_dq: tuple[float, float] = (0.0, 0.0)
    ) -> None: ...

    def step(
        self,
        i_dq: tuple[float, float],
        v_dc: float,
        omega_r: float,
        i_dq_ref: tuple[float, float],
        theta: float = 0.0,
    ) -> tuple[float, float]: ...


class Board(Protocol):
    """The face every board has: the Python ``DriveController``, the exported C library
    and the FMU (``pmsg_nmpc.export.board``)."""

    T_s: float
    T_s_outer: float
    delay: int

    def preroll_outer(self) -> OuterController:
        """The board's outer controller, reset, for the simulator's reduced-model
        pre-roll; ``start(StartState(outer_warm=True))`` then keeps what it reached."""
        ...

    def start(self, state: StartState) -> None: ...

    def step(self, m: Measurement) -> BoardOutput: ...

    @property
    def trips(self) -> tuple[Trip, ...]: ...


class DriveController:
    """The Python board: ``start(state)``, then ``step(measurement) -> BoardOutput`` every
    ``T_s`` (s).

    Built from its blocks (``sim.build.make_board`` builds them from a scenario):
    ``machine`` and ``bus`` are the board's model (what its designer believed), used for
    its restarts and the observer's start; ``load_observer`` replaces a load-current
    sensor, and ``load_feedforward`` (which needs it) feeds the change of its estimate
    into the current reference between outer steps; ``voltage_scale`` is the κ the NMPC
    reads; ``adaptation`` (with ``[nmpc] adapt``) is the flux estimator the NMPC
    predicts with, fed here every sample while the gates are on.
    """

    # Slots: the board's state is read and written every 25 µs; a slot is a little faster
    # than an instance dictionary, and the board holds nothing else.
    __slots__ = (
        "machine", "bus", "current_loop", "outer", "protection", "load_observer",
        "load_feedforward", "voltage_scale", "T_s", "T_s_outer", "ratio", "delay", "_k",
        "_protect", "_current_step", "_gates", "_i_ref", "_e_int", "_d_pending",
        "_d_before", "_omega", "_adaptation", "sample_delay",
    )  # fmt: skip

    def __init__(
        self,
        machine: MachineParams,
        bus: BusParams,
        current_loop: CurrentLoop,
        outer: OuterController,
        protection: Protection,
        T_s: float,
        load_observer: LoadObserver | None = None,
        load_feedforward: LoadFeedforward | None = None,
        voltage_scale: VoltageScale | None = None,
        adaptation: Adaptation | None = None,
    ) -> None:
        if load_feedforward is not None and load_observer is None:
            raise ParameterError("the load feed-forward needs the load observer's estimate")
        self.machine, self.bus = machine, bus
        self.current_loop, self.outer, self.protection = current_loop, outer, protection
        self.load_observer, self.load_feedforward = load_observer, load_feedforward
        self.voltage_scale = voltage_scale
        self.T_s, self.T_s_outer = float(T_s), float(outer.T_s)
        self.ratio = outer_ratio(self.T_s_outer, self.T_s)
        self.delay = current_loop.delay
        # s after the carrier peak at which its ADC samples: the current loop's choice
        # (t_d/2 with a dead-time compensation, where the ripple's mean lies; else 0)
        self.sample_delay = float(getattr(current_loop, "sample_delay", 0.0))
        self._k = 0
        self._adaptation = adaptation  # [nmpc] adapt: the flux estimator the NMPC reads
        # The per-sample calls, bound once (an attribute lookup less each, every 25 µs).
        self._protect, self._current_step = protection.update, current_loop.step

    @property
    def trips(self) -> tuple[Trip, ...]:
        return tuple(self.protection.trips)

    @property
    def d_next(self) -> tuple[float, float]:
        """The duty the PWM applies over the next interval as the last step left it (with
        ``delay`` 1 the duty that step computed; zeros with the gates off): what a
        simulator whose sample lies inside the period integrates that period with."""
        return self._d_pending

    def preroll_outer(self) -> OuterController:
        self.outer.reset()
        return self.outer

    def start(self, state: StartState) -> None:
        if not state.outer_warm:
            self.outer.reset()
        self._k = round(state.t_s / self.T_s)
        self.current_loop.reset(i_dq=state.i_dq, d_dq=state.d_dq)
        self.protection.reset()
        for block in (self.load_feedforward, self.voltage_scale):
            if block is not None:
                block.reset()
        if self.load_observer is not None:
            i_L = self._steady_load(state) if state.steady else 0.0
            self.load_observer.reset(state.v_dc, i_L)
        self._gates = True
        self._i_ref = state.i_ref
        self._e_int = math.nan
        self._d_pending = state.d_dq  # the duty the PWM applies from the next sample on
        self._d_before = state.d_dq  # the duty applied over the interval that ends now
        self._omega = math.nan
        if self._adaptation is not None:
            self._adaptation.reset()

    def _steady_load(self, state: StartState) -> float:
        """The load current (A) that holds the bus still in the board's model: the
        averaged bridge current of the start less the bleeder's."""
        (d_d, d_q), (i_d, i_q) = state.d_dq, state.i_dq
        return -0.75 * (d_d * i_d + d_q * i_q) - state.v_dc / self.bus.R

    def step(self, m: Measurement) -> BoardOutput:
        k = self._k
        self._k = k + 1
        outer_sample = k % self.ratio == 0
        if outer_sample:  # the speed is mechanical, slow: held per outer period
            self._omega = m.omega_r
        omega, i_dq, v_dc = self._omega, m.i_dq, m.v_dc
        t = k * self.T_s
        was_on, gates = self._gates, self._protect(t, m.i_abc, v_dc)
        if gates and (omega + m.theta) - (omega + m.theta) != 0.0:  # NaN or ±inf: no angle
            value = m.theta if math.isfinite(omega) else omega
            gates = self.protection.measurement_fault(t, value)
        self._gates = gates
        if gates and not was_on:  # restart: every block starts again from here
            self.outer.reset()
            for block in (self.load_feedforward, self.voltage_scale):
                if block is not None:
                    block.reset()
            self._d_pending = steady_state_duty(i_dq[0], i_dq[1], omega, v_dc, self.machine)
            self.current_loop.reset(i_dq=i_dq, d_dq=self._d_pending)
            if self._adaptation is not None:
                self._adaptation.restart()
        observer = self.load_observer
        i_load = m.i_load if observer is None else observer.i_L
        if self.voltage_scale is not None and gates:
            self.voltage_scale.update(i_dq, v_dc, self._d_before, omega)
        if self._adaptation is not None and gates:  # [nmpc] adapt: the flux estimator
            self._adaptation.update(i_dq, v_dc, self._d_before, omega)
        stats = None
        if outer_sample and gates:
            i_d_ref, i_q_ref, stats = self.outer.step(v_dc, i_load, omega)
            self._i_ref = (i_d_ref, i_q_ref)
            self._e_int = stats.e_int
            if self.load_feedforward is not None:
                self.load_feedforward.latch(i_load, i_d_ref, omega)
        i_ref = self._i_ref
        if gates:
            if self.load_feedforward is not None:
                i_ref = self.load_feedforward.reference(i_ref, i_load, v_dc)
            # the duty is modulated in the middle of the interval it is applied over (its
            # pulses centred sample_delay late with a dead time: the angle there)
            theta = m.theta + ((self.delay + 0.5) * self.T_s + self.sample_delay) * omega
            d = self._current_step(i_dq, v_dc, omega, i_ref, theta)
            if self.delay:
                d_apply, self._d_pending = self._d_pending, d
            else:
                d_apply = d
        else:
            d_apply = self._d_pending = (0.0, 0.0)
        self._d_before = d_apply
        if observer is not None:
            observer.update(v_dc, i_dq, d_apply)
        return _new(BoardOutput, (d_apply, gates, i_ref, i_load, self._e_int, stats))
