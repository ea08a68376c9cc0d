"""Compiled per-sample kernels: the plants' steps and the current controller's step.

``kernels.c`` (beside this file) holds C versions of the per-sample work, each the same
floating-point operations in the same order as its Python reference, which stays the
readable definition:

- ``reduced_bus_advance``: the bus of ``sim.loop.run_reduced_loop`` over an outer period;
- ``averaged_advance``: ``plant.averaged.AveragedPlant.advance`` under PWM;
- ``switching_advance``: ``plant.switching.SwitchingPlant.advance`` under PWM;
- ``current_step``: ``control.current_loop.controller.CurrentController.step``, a call of
  the current law of ``current_law.h`` (beside it too; the exported C controller compiles
  the same file) with its parameters and state in the structs mirrored below;
- ``format_columns``: ``numpy.savetxt(fmt="%.9g", delimiter=",")``, the same text
  (``results.write_csv``).

The objects call them when ``library()`` has them; tests/test_kernels.py runs closed
loops and single steps both ways and compares. The source is compiled on first use with
the system C compiler (``native.build``: ``$CC``, else ``cc``, else ``gcc``) into the
cache folder of the NMPC's solvers, under a hash of the sources (with ``current_law.h``),
the compiler's path and its flags, and loaded with cffi (its calls cost less than half
of ctypes', and these run every 25 µs); a build takes ≈ 0.6 s once per machine, a later
process loads the library in ≈ 1 ms. Without a
compiler, with a failing build or with ``PMSG_NMPC_COMPILED=0`` in the environment, the
Python implementations run (a failed build logs one warning). The ctypes mirror of the
law's structs below is checked against the C layout when the library loads.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.util
import logging
import os
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pmsg_nmpc.native.build import build_once, cache_dir, find_compiler

logger = logging.getLogger("pmsg_nmpc")

SOURCE = Path(__file__).with_name("kernels.c")
# The current law, included by kernels.c and shipped by export-c.
LAW_SOURCE = Path(__file__).with_name("current_law.h")
# The loads' current, included by kernels.c and by the grid's network.c.
LOAD_SOURCE = Path(__file__).with_name("load_current.h")
# No contraction into fused multiply-adds: the C code must round like Python does.
CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")

# Load kinds (plant.loads): i_L = v/R, a constant current, P/v (resistive below the knee).
LOAD_RESISTIVE, LOAD_CURRENT, LOAD_POWER = 0, 1, 2

# Rows the switching kernel reports per carrier period (start + at most 6 commanded
# edges + 3 falling edges the dead time carried over from the previous period).
MAX_EVENTS = 10

_double, _int, _ptr = ctypes.c_double, ctypes.c_int, ctypes.c_void_p
_pair, _matrix = _double * 2, (_double * 2) * 2


class CurrentLawGains(ctypes.Structure):
    """``current_law_gains_t``: per axis (d, q) a, b, hold, l_i, l_delta, T, k_i, k_u;
    d_max, the reference governor's i_govern (A) and v_govern (-), the dead-time
    compensation's dt_comp (-) and dt_band (A), the device-drop compensation's drop_comp
    (V), delay (0 or 1)."""

    _fields_ = [
        *((name, _pair) for name in ("a", "b", "hold", "l_i", "l_delta", "T", "k_i", "k_u")),
        ("d_max", _double),
        ("i_govern", _double),
        ("v_govern", _double),
        ("dt_comp", _double),
        ("dt_band", _double),
        ("drop_comp", _double),
        ("delay", _int),
    ]


class CurrentLawModel(ctypes.Structure):
    """``current_law_model_t``, the per-speed model: Φ, Γ (row-major), e, D_u, D_x, v_0;
    the compensation's edge model: ω (rad/s), ripple (A/V, d and q), quarter_t (s)."""

    _fields_ = [("phi", _matrix), ("gamma", _matrix), ("e", _pair), ("d_u", _matrix),
                ("d_x", _matrix), ("v_0", _pair), ("omega", _double), ("ripple", _pair),
                ("quarter_t", _double)]  # fmt: skip


# The model's doubles in that order (CurrentController fills them as one array).
N_MODEL = ctypes.sizeof(CurrentLawModel) // ctypes.sizeof(_double)


class CurrentLawParams(ctypes.Structure):
    """kernels.c's ``current_law_params_t``: the gains, then the model."""

    _fields_ = [("gains", CurrentLawGains), ("model", CurrentLawModel)]


class CurrentLawState(ctypes.Structure):
    """``current_law_state_t``: prior, delta, d_applied (per axis), theta (the angle the
    next duty is modulated at, set before each step), comp (the dead-time compensation in
    d_applied, per axis) and saturated."""

    _fields_ = [("prior", _pair), ("delta", _pair), ("d_applied", _pair), ("theta", _double),
                ("comp", _pair), ("saturated", _int)]  # fmt: skip


def model_array(params: CurrentLawParams) -> ctypes.Array:
    """The model of ``params`` as one array of N_MODEL doubles (its memory, not a copy)."""
    return (_double * N_MODEL).from_buffer(params, CurrentLawParams.model.offset)


# What pmsg_current_law_layout reports for structs laid out as the ctypes ones above.
_LAYOUT = (
    ctypes.sizeof(CurrentLawParams),
    CurrentLawParams.model.offset,
    ctypes.sizeof(CurrentLawState),
    CurrentLawState.saturated.offset,
)

# The functions of kernels.c as cffi declares them (the structs by address: their layout
# is the ctypes mirror's above, checked at load).
_DECLARATIONS = """
int pmsg_reduced_bus_advance(const double *plant, double *v, double i_d, double i_q,
    double omega, int load_kind, double load_value, double v_knee, double dt, int substeps);
void pmsg_averaged_advance(const double *plant, double *x, double d_d, double d_q,
    double omega, int load_kind, double load_value, double v_knee, double dt, int substeps);
int pmsg_switching_advance(const double *sw, double *x, double d_d, double d_q,
    double theta, double omega, int kind, double value, double knee, double *events);
void pmsg_current_step(void *p, void *s, double y0, double y1, double v_dc, double ref0,
    double ref1, double *out);
void pmsg_current_law_layout(long *out);
long pmsg_format_columns(const double *const *cols, const long *strides, int ncols,
    long start, long rows, char *out);
"""


@functools.cache
def ffi() -> Any:
    """The cffi interface of kernels.c. cffi, not ctypes: its calls cost ≈ 0.3 µs against
    ctypes' ≈ 0.7–1.1 µs (measured with eight and ten arguments), and these are called
    every 25 µs. The declarations are parsed once per machine (cffi's out-of-line ABI
    mode: the parser costs ≈ 25 ms of CPU, a process would pay it on every run) into a
    small Python module in the cache folder, keyed on them and on cffi's version; a
    process imports that module (≈ 1 ms)."""
    import _cffi_backend

    text = _DECLARATIONS + _cffi_backend.__version__
    name = "pmsg_nmpc_kernels_ffi_" + hashlib.sha256(text.encode()).hexdigest()[:16]
    target = build_once(cache_dir() / f"{name}.py", lambda tmp: _emit_ffi_module(name, tmp))
    spec = importlib.util.spec_from_file_location(name, target)
    assert spec is not None and spec.loader is not None  # a .py file always has both
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ffi


def _emit_ffi_module(name: str, tmp: Path) -> Path:
    import cffi

    builder = cffi.FFI()
    builder.set_source(name, None, compiler_verbose=0)  # no "generating ..." on stdout
    builder.cdef(_DECLARATIONS)
    module = tmp / f"{name}.py"
    builder.emit_python_code(str(module))
    return module


def kernel_load(load_current: Callable[[float], float]) -> tuple[int, float, float] | None:
    """(kind, value, knee) of the kernels' load when ``load_current`` is the ``current``
    method of a load of ``plant.loads``, else None (a load the kernels do not know)."""
    if getattr(load_current, "__name__", "") != "current":
        return None
    global _last
    load = getattr(load_current, "__self__", None)
    last = _last  # one read: another thread may replace it (never half of it)
    if load is last[0]:  # the same load as the last sample's (loads are frozen)
        return last[1]
    args = _load_args(load)
    _last = (load, args)
    return args


# The last load kernel_load saw and its arguments (the reference keeps it alive, so the
# identity test cannot match a new object at a recycled address).
_last: tuple[object, tuple[int, float, float] | None] = (None, None)


# The loads of plant.loads the kernels know: class name → (kind, value, knee attributes).
# They are named, not imported: this package needs only the standard library (plant.loads
# imports params, which imports numpy). The exact class (module and name, no subclass) is
# required, as a subclass may change ``current``.
_LOADS_MODULE = "pmsg_nmpc.plant.loads"
_LOAD_KINDS = {
    "ConstantPowerLoad": (LOAD_POWER, "power", "v_knee"),
    "ResistiveLoad": (LOAD_RESISTIVE, "resistance", None),
    "ConstantCurrentLoad": (LOAD_CURRENT, "current_A", None),
}


def _load_args(load: object) -> tuple[int, float, float] | None:
    cls = type(load)
    known = _LOAD_KINDS.get(cls.__qualname__) if cls.__module__ == _LOADS_MODULE else None
    if known is None:
        return None
    kind, value, knee = known
    return kind, float(getattr(load, value)), (float(getattr(load, knee)) if knee else 0.0)


def enabled() -> bool:
    """True unless the environment sets ``PMSG_NMPC_COMPILED=0``."""
    return os.environ.get("PMSG_NMPC_COMPILED", "1") != "0"


def library() -> Any:
    """The compiled kernels, or None (then the Python implementations run)."""
    return _load() if enabled() else None


def double_pointer(address: int) -> Any:
    """A cffi ``double *`` to ``address`` (a float64 array's ``ctypes.data``; the array
    must outlive the pointer)."""
    return ffi().cast("double *", address)


def void_pointer(address: int) -> Any:
    """A cffi ``void *`` to ``address`` (a ctypes struct's ``ctypes.addressof``)."""
    return ffi().cast("void *", address)


@functools.cache
def _load() -> Any:
    compiler = find_compiler()
    if compiler is None:
        logger.warning("no C compiler: the plant and current-loop steps run in Python")
        return None
    source = SOURCE.read_bytes() + LAW_SOURCE.read_bytes() + LOAD_SOURCE.read_bytes()
    key = hashlib.sha256(source + repr((compiler, CFLAGS)).encode()).hexdigest()[:32]
    try:
        lib = ffi().dlopen(str(_build(compiler, cache_dir() / f"kernels_{key}.so")))
    except (OSError, subprocess.CalledProcessError) as exc:
        detail = getattr(exc, "stderr", None) or exc
        logger.warning("the kernels did not build (%s): steps run in Python", str(detail)[:500])
        return None
    layout = ffi().new("long[4]")
    lib.pmsg_current_law_layout(layout)
    if tuple(layout) != _LAYOUT:  # an edit of one side only: not a machine's problem
        raise RuntimeError(
            f"the structs of kernels.py are not those of current_law.h: layout "
            f"{tuple(layout)} in C, {_LAYOUT} in ctypes"
        )
    return lib


def _build(compiler: str, target: Path) -> Path:
    def compile_in(tmp: Path) -> Path:
        logger.info("compiling the simulation kernels (once; cached in %s)", target.parent)
        so = tmp / "kernels.so"
        subprocess.run(
            [compiler, *CFLAGS, str(SOURCE), "-o", str(so), "-lm"],
            check=True,
            capture_output=True,
            text=True,
        )
        return so

    return build_once(target, compile_in)
