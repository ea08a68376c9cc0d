"""Result files of a run: timeseries.csv, timeseries.mat, metrics.json and figures.

Writes are atomic: everything is written into a temporary folder beside the target and
moved into place only when all files are complete, so a failed run or write leaves no
half-written result files.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.io import savemat

from pmsg_nmpc.metrics import phase_quantities
from pmsg_nmpc.sim import SimResult

TIMESERIES_COLUMNS = (
    "t_s", "v_dc_V", "e_int_Vs", "i_d_A", "i_q_A", "i_d_ref_A", "i_q_ref_A", "d_d", "d_q",
    "i_a_A", "i_b_A", "i_c_A", "d_a", "d_b", "d_c", "i_load_A", "speed_rpm", "theta_rad",
)  # fmt: skip


def timeseries_table(result: SimResult) -> np.ndarray:
    """The run on the inner sample grid, columns ``TIMESERIES_COLUMNS``."""
    i_abc, d_abc = phase_quantities(result)
    names = ("t", "v_dc", "e_int", "i_d", "i_q", "i_d_ref", "i_q_ref", "d_d", "d_q")
    return np.column_stack(
        [result[n] for n in names]
        + [i_abc, d_abc, result["i_load"], result["speed_rpm"], result["theta"]]
    )


def write_atomically(out_dir: Path, writers: dict[str, Callable[[Path], None]]) -> list[Path]:
    """Call ``writers[name](tmp_path)`` for each file, then move all into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".partial-", dir=out_dir))
    try:
        for name, write in writers.items():
            write(tmp / name)
        final = []
        for name in writers:
            os.replace(tmp / name, out_dir / name)
            final.append(out_dir / name)
        return final
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def timeseries_writers(result: SimResult) -> dict[str, Callable[[Path], None]]:
    """Writers of timeseries.csv and timeseries.mat."""
    table = timeseries_table(result)

    def csv(path: Path) -> None:
        np.savetxt(
            path, table, delimiter=",", header=",".join(TIMESERIES_COLUMNS), comments="", fmt="%.9g"
        )

    def mat(path: Path) -> None:
        savemat(
            path,
            {name: table[:, k] for k, name in enumerate(TIMESERIES_COLUMNS)},
            do_compression=True,
        )

    return {"timeseries.csv": csv, "timeseries.mat": mat}


def json_safe(obj: object) -> object:
    """The object with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def json_writer(obj: object) -> Callable[[Path], None]:
    """Writer of strict JSON (NaN and infinities as null)."""

    def write(path: Path) -> None:
        path.write_text(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")

    return write
