"""``pmsg-nmpc sweep`` on a grid scenario: a sweep file whose base is a grid, its axes
the grid sweep's (docs/microgrid.md), run on a local Dask cluster of two workers into
the same results folder as a one-generator sweep."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import pmsg_nmpc.grid.sweep  # noqa: F401  (registers the grid bases)
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.sweep.run import plan
from pmsg_nmpc.sweep.spec import load_sweep
from pmsg_nmpc.sweep.store import read_keys, read_rows

# the aircraft bus before its load step: 30 ms after a 20 ms grid pre-roll
SPEC = """
name = "droop"
base = "microgrid/aircraft"
keep_worst = 1
worst_metric = "dip_V"
[set]
duration_s = 0.03
"grid.preroll_s" = 0.02
"grid.restoration" = false
[grid]
"g1.droop_V_per_kW" = [0.25, 0.5]
"""


def _main(argv: list[str], monkeypatch) -> int:
    from pmsg_nmpc.cli import main

    monkeypatch.setattr(sys, "argv", ["pmsg-nmpc", *argv])
    try:
        main()
    except SystemExit as end:
        return int(end.code or 0)
    return 0


def test_cli_sweep_of_a_grid_on_two_workers(tmp_path: Path, capsys, monkeypatch):
    spec_file = tmp_path / "droop.toml"
    spec_file.write_text(SPEC)
    out = tmp_path / "out"
    code = _main(["sweep", str(spec_file), "--out", str(out), "--workers", "2"], monkeypatch)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "2 points, 2 runs" in captured.err
    assert "2 runs computed on 2 workers" in captured.err
    points = pq.read_table(out / "points.parquet").to_pylist()
    assert [p["param.g1.droop_V_per_kW"] for p in points] == [0.25, 0.5]
    rows = sorted(read_rows(out), key=lambda r: r["point"])
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert all(r["verdict.passed"] and r["worker"].startswith("tcp://") for r in rows)
    assert all(abs(r["grid.energy_balance"]) < 1e-8 for r in rows)
    # the droop law: a steeper droop on g1 moves load from g1 to g2
    power = [json.loads(r["grid.metrics_json"])["units"] for r in rows]
    g1 = [p["g1"]["levels"][-1]["power_kW"] for p in power]
    g2 = [p["g2"]["levels"][-1]["power_kW"] for p in power]
    assert g1[1] < g1[0] and g2[1] > g2[0]
    # a row is its point's run: the lowest node voltage of the same grid run here
    spec_points, runs = plan(load_sweep(spec_file))
    here = simulate_grid(spec_points[1].scenario)
    lowest = min(float(here.x[:, k].min()) for k in range(len(here.grid.node_names)))
    assert rows[1]["v_dc_min_V"] == pytest.approx(lowest, rel=1e-12)
    # resumable: every planned key is stored, a rerun has nothing to run
    assert set(read_keys(out)) == {p.key for p in runs}
    # keep_worst: the run of the larger dip kept its time series, the grid's columns
    worst = max(rows, key=lambda r: r["dip_V"])
    series = pq.read_table(out / "timeseries" / f"{worst['key']}.parquet")
    assert {"t_s", "v_main_V", "p_g1_W", "p_battery_W"} <= set(series.column_names)
    assert len(list((out / "timeseries").iterdir())) == 1
    v_main = series.column("v_main_V").to_numpy()
    main = json.loads(worst["grid.metrics_json"])["nodes"]["main"]
    assert v_main.min() == pytest.approx(main["v_min_V"], rel=1e-12)


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ('"g9.droop_V_per_kW" = [1.0]', "no unit, cable or node 'g9'"),
        ('"g1.colour" = ["red"]', "not a generator parameter"),
    ],
)
def test_a_bad_grid_axis_is_refused_before_any_run(tmp_path, capsys, monkeypatch, line, words):
    spec_file = tmp_path / "bad.toml"
    spec_file.write_text(SPEC.replace('"g1.droop_V_per_kW" = [0.25, 0.5]', line))
    code = _main(["sweep", str(spec_file), "--out", str(tmp_path / "out")], monkeypatch)
    err = capsys.readouterr().err
    assert code == 2 and words in err and "point #0" in err
    assert not (tmp_path / "out").exists()
