"""simulate and compare on grid scenarios, through the command line."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from pmsg_nmpc.cli import app
from pmsg_nmpc.sim.scenario import resources


def _aircraft_text() -> str:
    path = resources.files("pmsg_nmpc.sim.scenarios") / "microgrid" / "aircraft.toml"
    return path.read_text()


def test_simulate_a_grid_writes_its_folder_and_verdict(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["simulate", "microgrid/aircraft", "--out", str(out)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["verdict"]["passed"]
    assert set(metrics["nodes"]) == {"g1", "g2", "main"}
    assert abs(metrics["energy_balance"]["relative"]) < 1e-8
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert {"t_s", "v_main_V", "p_g1_W", "p_battery_W", "soc_battery"} <= set(header)
    assert (out / "grid_voltages.png").stat().st_size > 0


def test_simulate_without_the_battery_names_the_load_and_exits_1(tmp_path):
    text = _aircraft_text()
    start = text.index('[[unit]]\nname = "battery"')
    end = text.index("[[load]]")
    path = tmp_path / "no_battery.toml"
    path.write_text(text[:start] + text[end:])
    result = CliRunner().invoke(
        app, ["simulate", str(path), "--out", str(tmp_path / "run"), "--no-plots"]
    )
    assert result.exit_code == 1
    assert "load actuators exceeds the remaining capability" in result.output


def test_compare_on_a_grid_runs_the_sharing_laws_side_by_side(tmp_path):
    text = re.sub(r"duration_s = [0-9.]+", "duration_s = 0.07", _aircraft_text())
    text = text.replace("preroll_s = 0.2", "preroll_s = 0.02")
    path = tmp_path / "short.toml"
    path.write_text(text)
    out = tmp_path / "cmp"
    result = CliRunner().invoke(app, ["compare", str(path), "--out", str(out)])
    assert result.exit_code == 0, result.output
    runs = json.loads((out / "comparison.json").read_text())["runs"]
    assert [r["variant"] for r in runs] == ["droop-PI", "droop-NMPC", "coordinated-NMPC"]
    for run in runs:  # the load step at 0.05 s, one event within the run
        assert len(run["events"]) == 1 and run["events"][0]["pilot_dip_V"] > 0
    assert "coordinated-NMPC" in result.output


@pytest.mark.parametrize("how", ["unit", "option"])
def test_simulate_runs_a_grid_with_the_switching_model(tmp_path, how):
    """g1's ``model = "switching"`` in its [[unit]], or ``--model switching`` for every
    generator (the aircraft with a 20 ms pre-roll, over 20 ms)."""
    text = _aircraft_text().replace("preroll_s = 0.2", "preroll_s = 0.02")
    if how == "unit":  # g1's table: the first controller line
        text = text.replace(
            'controller = "pi-mtpa"', 'controller = "pi-mtpa"\nmodel = "switching"', 1
        )
    path = tmp_path / "aircraft.toml"
    path.write_text(text)
    out = tmp_path / "run"
    args = ["simulate", str(path), "--duration", "0.02", "--out", str(out)]
    args += ["--model", "switching"] if how == "option" else []
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "verdict: passed" in result.output
    assert "switching units' coupling" in result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert abs(metrics["energy_balance"]["relative"]) < 3e-8  # test_grid_switching.py
    assert metrics["energy_balance"]["coupling_J"] != 0.0
