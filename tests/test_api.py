"""The public API: what ``pmsg_nmpc`` exports, the shipped examples, the import structure."""

from __future__ import annotations

import ast
import os
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pmsg_nmpc

SRC = Path(pmsg_nmpc.__file__).parent
EXAMPLES = Path(__file__).parent.parent / "examples"


def test_every_public_name_resolves():
    assert set(pmsg_nmpc.__all__) == set(pmsg_nmpc._EXPORTS)
    for name in pmsg_nmpc.__all__:
        assert getattr(pmsg_nmpc, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        pmsg_nmpc.nope  # noqa: B018


def test_importing_the_package_loads_no_solver():
    # The exports are lazy: the CLI's quick commands must not pay for CasADi and cvxpy.
    code = "import sys, pmsg_nmpc; print('casadi' in sys.modules, 'cvxpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def _fresh_process(code: str, **env: str) -> str:
    environ = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"} | env
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=environ
    )
    return run.stdout.strip()


def test_cli_gives_numpy_one_blas_thread_and_leaves_scipy_alone():
    # numpy is imported (by the CLI, with the variable set) before anything else can,
    # and the variable is gone again for scipy's BLAS; a user's setting is left as it is.
    check = "import os, sys, pmsg_nmpc.cli; print('numpy' in sys.modules, {})"
    env = "os.environ.get('OPENBLAS_NUM_THREADS')"
    assert _fresh_process(check.format(env)).split() == ["True", "None"]
    assert _fresh_process(check.format(env), OPENBLAS_NUM_THREADS="2").split() == ["True", "2"]
    # ... so that importing the CLI changes no result computed with scipy's BLAS (SLSQP's
    # last digits depend on its thread count): the largest power at a point of the envelope
    power = (
        "from pmsg_nmpc.control.optimal import max_deliverable_power; "
        "from pmsg_nmpc.params import bmw_i3; "
        "print(repr(max_deliverable_power(bmw_i3(), 7607.6019537163975, 564.3556151783326, True)))"
    )
    assert _fresh_process("import pmsg_nmpc.cli; " + power) == _fresh_process(power)


def test_result_to_dataframe_is_the_csv(tmp_path):
    """``to_dataframe`` has every column of timeseries.csv, with its names and values."""
    import pandas as pd

    from pmsg_nmpc.io.result_files import timeseries_writers
    from pmsg_nmpc.sim.result import COLUMNS, TIMESERIES_COLUMNS, timeseries_columns

    rng = np.random.default_rng(1)
    data = rng.uniform(-1.0, 1.0, (5, len(COLUMNS)))
    data[:, COLUMNS.index("speed_rpm")] = 4000.0
    result = pmsg_nmpc.SimResult(data, (), 25e-6, 0.5e-3, 1.25e-4, (), None, False, 0.0)
    machine = pmsg_nmpc.bmw_i3()
    frame = result.to_dataframe(machine)
    timeseries_writers(result, machine)["timeseries.csv"](tmp_path / "timeseries.csv")
    csv = pd.read_csv(tmp_path / "timeseries.csv")
    assert list(frame.columns) == list(TIMESERIES_COLUMNS) == list(csv.columns)
    assert (frame["v_dc_V"].to_numpy() == result["v_dc"]).all()
    for name, values in timeseries_columns(result, machine).items():
        assert (frame[name].to_numpy() == values).all(), name
    # The CSV's text keeps 9 significant digits ("%.9g"): 5e-9 relative at worst.
    np.testing.assert_allclose(csv.to_numpy(), frame.to_numpy(), rtol=1e-8, atol=1e-300)


@pytest.mark.parametrize(
    "script, expected",
    [
        ("paper_case.py", "back within ±1 %"),
        ("own_machine.py", "largest deliverable power"),
        ("comparison.py", "regulation lost at"),
    ],
)
def test_examples_run(script, expected, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [script, str(tmp_path / "out")])
    runpy.run_path(str(EXAMPLES / script), run_name="__main__")
    assert expected in capsys.readouterr().out
    if script == "paper_case.py":
        assert (tmp_path / "out" / "paper_case.png").stat().st_size > 10_000


def _all_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "pmsg_nmpc":
            # from pmsg_nmpc import frames: the module pmsg_nmpc.frames (the version
            # string is metadata, importable everywhere)
            found.update(f"pmsg_nmpc.{a.name}" for a in node.names if a.name != "__version__")
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return found


def _imports(path: Path) -> set[str]:
    return {m for m in _all_imports(path) if m.startswith("pmsg_nmpc")}


# What each part of the package may import from the package: one rule per folder (and
# per top-level module), no exceptions. Imports run one way: params → plant → control →
# sim → analysis / io → sweep, export → cli, with native/ (the C toolchain, the compiled
# kernels and the disk cache) a leaf that needs only the standard library.
BASE = {"errors", "params", "frames", "native"}
MAY_IMPORT = {
    "errors": {"errors"},
    "frames": set(),
    "params": {"errors"},
    "native": {"errors", "native"},
    "plant": BASE | {"plant"},
    "control": BASE | {"plant", "control"},
    "sim": BASE | {"plant", "control", "sim"},
    "io": BASE | {"plant", "control", "sim", "io"},
    "analysis": BASE | {"plant", "control", "sim", "io", "analysis"},
    "sweep": BASE | {"plant", "control", "sim", "io", "analysis", "sweep"},
    "export": BASE | {"plant", "control", "sim", "io", "export"},
    "grid": BASE | {"plant", "control", "sim", "io", "analysis", "sweep", "grid"},
}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_import_structure_runs_one_way():
    for path in SRC.rglob("*.py"):
        part = path.relative_to(SRC).parts[0].removesuffix(".py")
        if part in ("cli", "__init__"):
            continue  # the command line and the public names import whatever they expose
        for module in _imports(path):
            assert _part(module) in MAY_IMPORT[part], (path, module)
    # plant/ is physics and sensors; control/ uses the physics functions (machine, bus,
    # loads) and the sensors' measurement type, never a plant model.
    allowed = {"machine", "bus", "loads", "sensors"}
    for path in (SRC / "control").rglob("*.py"):
        for module in _imports(path):
            if module.startswith("pmsg_nmpc.plant"):
                assert module.split(".")[2] in allowed, (path, module)
    # native/ needs only the standard library and cffi (the kernels' calls; its backend
    # module loads the parsed declarations): a warm process loads compiled code without
    # numpy or CasADi.
    CFFI = {"cffi", "_cffi_backend"}
    for path in (SRC / "native").rglob("*.py"):
        for module in _all_imports(path):
            if not module.startswith("pmsg_nmpc"):
                name = module.split(".")[0]
                assert name in sys.stdlib_module_names or name in CFFI, (path, module)
