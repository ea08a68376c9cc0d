"""Sweeps on Dask: spec parsing and expansion, bad sweep files (one line, exit 2), and a
real scheduler and workers started as separate processes on 127.0.0.1: a worker killed
mid-sweep, an interrupted sweep resumed, the cluster's rows equal to a serial run's.

Tolerances: none. Rows are compared exactly (the simulation is deterministic); only the
columns that measure time or name the worker are left out.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_bad_input import assert_one_line_error, run_cli

from pmsg_nmpc.sweep.run import run_serial, run_sweep
from pmsg_nmpc.sweep.spec import capability_kw, distinct, expand, load_sweep
from pmsg_nmpc.sweep.store import read_rows

SHORT = """
base = "case1"
[set]
duration_s = 0.01
"load.1.t_s" = 0.005
"""


def sweep_file(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- spec parsing and expansion ---------------------------------------------------------


def test_grid_times_draws_expand_in_order(tmp_path):
    path = sweep_file(
        tmp_path,
        "seed = 7\nsamples = 3\n"
        + SHORT
        + """
[grid]
"speed.speed_rpm" = [6000, 7000]
controller = ["nmpc", "pi-mtpa"]
[random]
"plant.machine.L_q" = "±20%"
"plant.bus.C" = {uniform = [0.9e-3, 1.1e-3]}
""",
    )
    points = expand(load_sweep(path))
    assert len(points) == 2 * 2 * 3
    assert [p.params["sample"] for p in points[:4]] == [0, 1, 2, 0]
    assert points[0].params["speed.speed_rpm"] == 6000 and points[-1].params["controller"] == (
        "pi-mtpa"
    )
    for p in points:
        assert p.scenario.speed.rpm(0.0) == p.params["speed.speed_rpm"]
        assert p.scenario.controller == p.params["controller"]
        lq = p.scenario.plant_machine.L_q
        assert lq == p.params["plant.machine.L_q"]
        assert 0.8 * 0.255e-3 <= lq <= 1.2 * 0.255e-3
        assert p.scenario.machine.L_q == 0.255e-3  # the controllers' model is untouched
        assert 0.9e-3 <= p.scenario.plant_bus.C <= 1.1e-3
    # draw k is the same plant at every grid point, and the seed fixes the draws
    assert points[1].params["plant.machine.L_q"] == points[4].params["plant.machine.L_q"]
    again = expand(load_sweep(path))
    assert [p.key for p in again] == [p.key for p in points]
    assert len({p.key for p in points}) == len(points)


def test_fraction_helper_and_list_index(tmp_path):
    path = sweep_file(
        tmp_path,
        SHORT
        + """
[grid]
"load.1.bus_power_fraction" = [0.5, 1.0]
"speed.speed_rpm" = [3000]
""",
    )
    points = expand(load_sweep(path))
    for p, f in zip(points, (0.5, 1.0), strict=True):
        edge = capability_kw(p.scenario, 0.005)
        assert p.extra["capability_kw.1"] == edge
        assert p.params["load.1.bus_power_kw"] == f * edge
        load = p.scenario.load.segments[1][1]
        bus = p.scenario.bus
        assert load.power + bus.v_ref**2 / bus.R == pytest.approx(1e3 * f * edge, rel=1e-12)


def test_repeated_scenarios_are_one_run(tmp_path):
    path = sweep_file(tmp_path, SHORT + '[grid]\n"speed.speed_rpm" = [7000, 7000.0]\n')
    points = expand(load_sweep(path))
    assert len(points) == 2 and points[0].key == points[1].key
    assert distinct(points) == points[:1]


@pytest.mark.parametrize(
    "text, words",
    [
        ('base = "case1"\nbogus = 1\n', ("unknown key(s) bogus",)),
        ('base = "nope"\n', ("base 'nope'", "not a shipped scenario")),
        (SHORT + "[grid]\ncontroller = []\n", ("[grid] controller", "non-empty list")),
        (SHORT + '[grid]\n"nmpc.N" = {linspace = [5, 10]}\n', ("nmpc.N", "linspace")),
        (SHORT + '[random]\n"bus.C" = "20%"\n', ("[random] bus.C", "±P%")),
        (SHORT + '[random]\n"bus.C" = {uniform = [2, 1]}\n', ("uniform needs a < b",)),
        ("samples = 3\n" + SHORT, ("samples = 3", "[random]")),
        (SHORT + '[grid]\n"machine.Lq" = [1e-4]\n', ("machine.Lq", "unknown key Lq", "L_q?")),
        (SHORT + '[grid]\n"load.5.bus_power_kw" = [10]\n', ("point #0", "load.5", "index")),
        (
            SHORT + '[grid]\n"speed.speed_rpm" = [7000, 12000]\n',
            ("point #1", "speed.speed_rpm=12000", "n_max_rpm"),
        ),
        (SHORT + '[grid]\ncontroller = ["nmpc", "mpc"]\n', ("point #1", "controller = 'mpc'")),
        (SHORT + '[random]\n"description" = "±10%"\n', ("relative draw needs a number",)),
        (SHORT + '[grid]\n"bus.C" = [1e-3]\n[random]\n"bus.C" = "±5%"\n', ("more than one",)),
    ],
)
def test_bad_sweep_files_one_line_exit_2(tmp_path, capsys, monkeypatch, text, words):
    path = sweep_file(tmp_path, text)
    result = run_cli(["sweep", path, "--out", tmp_path / "out"], capsys, monkeypatch)
    assert_one_line_error(result, *words)
    assert not (tmp_path / "out").exists()  # nothing started


def test_out_folder_that_is_not_a_sweep_folder(tmp_path, capsys, monkeypatch):
    path = sweep_file(tmp_path, SHORT)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    result = run_cli(["sweep", path, "--out", tmp_path / "other"], capsys, monkeypatch)
    assert_one_line_error(result, "not a pmsg-nmpc sweep folder")


# --- a real scheduler and workers, separate processes on 127.0.0.1 ------------------------

TIMING = {"wall_time_s", "sim_wall_time_s", "worker", "outer_deadline_misses"}
# an overall deadline for what a busy machine may take long over (starting processes,
# a scheduler noticing a death), never a window something must land in
PATIENCE_S = 300

# Preloaded into the worker that is killed: every run it is given is held (it never
# ends), its key written to the file PMSG_TEST_HELD_RUN first. So the worker has a run in
# flight when it is killed, and the run cannot end on it first, on any machine.
HOLDING_WORKER = """
import os
import time
from pathlib import Path

import pmsg_nmpc.sweep.run as run


def held_run_point(scenario, key, keep_timeseries=False):
    marker = Path(os.environ["PMSG_TEST_HELD_RUN"])
    part = marker.with_name(marker.name + ".part")
    part.write_text(key)
    os.replace(part, marker)
    end = time.monotonic() + 600  # a test that is gone does not leave this behind
    while time.monotonic() < end:
        time.sleep(0.05)
    raise RuntimeError("held run: the worker was not killed")


run.run_point = held_run_point  # the task names run.run_point; unpickled here, it is this
"""


def comparable(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING and not k.startswith("outer_solve")}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_worker(
    address: str, port: int, preload: Path | None = None, env: dict | None = None
) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
            "--no-nanny", "--host", "127.0.0.1", "--worker-port", str(port),
            "--no-dashboard", "--death-timeout", str(PATIENCE_S),
            *(["--preload", str(preload)] if preload is not None else []),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        env=None if env is None else os.environ | env,
    )  # fmt: skip


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture(scope="module")
def cluster():
    """A `dask scheduler` and two `dask worker` processes; always torn down."""
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [
        subprocess.Popen(
            [
                sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                "--port", str(port), "--no-dashboard",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    ]  # fmt: skip
    client = None
    try:
        procs += [start_worker(address, free_port()) for _ in range(2)]
        client = Client(address, timeout=PATIENCE_S)
        client.wait_for_workers(2, timeout=PATIENCE_S)
        yield address, client, procs
    finally:
        if client is not None:
            client.close()
        for proc in reversed(procs):
            stop(proc)


def short_sweep(tmp_path: Path, powers=(45, 50, 55, 60), duration=0.01) -> Path:
    # Without the NMPC's deadline: where it binds, a run depends on the machine's speed,
    # and the rows of a run on a worker and in this process must be equal.
    text = f"""
base = "case1"
[set]
duration_s = {duration}
"load.1.t_s" = {duration / 2}
"nmpc.deadline_share" = 0.0
[grid]
"load.1.bus_power_kw" = {list(powers)}
controller = ["nmpc", "pi-mtpa"]
"""
    return sweep_file(tmp_path, text)


def test_cluster_rows_equal_serial_rows(cluster, tmp_path):
    _, client, _ = cluster
    spec = load_sweep(short_sweep(tmp_path, powers=(45, 55, 62.25)))
    runs = distinct(expand(spec))
    outcome = run_sweep(spec, tmp_path / "out", client, runs)
    assert len(outcome.computed) == 6 and not outcome.lost
    rows = {r["key"]: r for r in read_rows(tmp_path / "out")}
    assert len(rows) == 6
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in rows.values())
    for serial in run_serial(runs):
        assert comparable(rows[serial["key"]]) == comparable(serial)
    assert all(r["status"] == "ok" for r in rows.values())


def test_interrupted_sweep_resumes_without_recomputing(cluster, tmp_path):
    _, client, _ = cluster
    spec = load_sweep(short_sweep(tmp_path))
    runs = distinct(expand(spec))
    seen: list[str] = []

    def interrupt(row: dict) -> None:
        seen.append(row["key"])
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path / "out", client, runs, on_result=interrupt, chunk_rows=2)
    first = {r["key"]: r for r in read_rows(tmp_path / "out")}
    assert set(first) == set(seen)  # what was reported was stored, nothing more
    outcome = run_sweep(spec, tmp_path / "out", client, runs)
    assert set(outcome.computed) == {p.key for p in runs} - set(first)
    assert outcome.skipped == len(first)
    rows = read_rows(tmp_path / "out")
    assert sorted(r["key"] for r in rows) == sorted(p.key for p in runs)  # each once
    for r in rows:
        if r["key"] in first:  # the stored row, not a recomputation
            assert (r["wall_time_s"], r["worker"]) == (
                first[r["key"]]["wall_time_s"],
                first[r["key"]]["worker"],
            )
    again = run_sweep(spec, tmp_path / "out", client, runs)
    assert again.computed == [] and again.skipped == len(runs)


def test_changed_point_is_recomputed(cluster, tmp_path):
    _, client, _ = cluster
    path = short_sweep(tmp_path, powers=(45, 50))
    spec = load_sweep(path)
    run_sweep(spec, tmp_path / "out", client, distinct(expand(spec)))
    path.write_text(path.read_text().replace("[45, 50]", "[45, 52]"))
    spec = load_sweep(path)
    outcome = run_sweep(spec, tmp_path / "out", client, distinct(expand(spec)))
    assert len(outcome.computed) == 2 and outcome.skipped == 2  # the two 52 kW runs


def test_killed_worker_loses_no_run(cluster, tmp_path):
    address, client, procs = cluster
    port = free_port()
    held = tmp_path / "held_run"
    preload = tmp_path / "holding_worker.py"
    preload.write_text(HOLDING_WORKER)
    victim = start_worker(address, port, preload, {"PMSG_TEST_HELD_RUN": str(held)})
    procs.append(victim)  # torn down by the fixture in any case
    victim_address = f"tcp://127.0.0.1:{port}"
    client.wait_for_workers(3, timeout=PATIENCE_S)
    spec = load_sweep(short_sweep(tmp_path, duration=0.03))
    runs = distinct(expand(spec))
    in_flight: list[tuple] = []

    def kill_victim(row: dict) -> None:
        # at the first row (mid-sweep: the held run cannot end before the kill), once the
        # victim has started its run
        if in_flight:
            return
        deadline = time.monotonic() + PATIENCE_S
        while not held.exists():
            assert time.monotonic() < deadline, "the victim was given no run"
            time.sleep(0.05)
        in_flight.append(tuple(client.processing().get(victim_address, ())))
        os.kill(victim.pid, signal.SIGKILL)

    outcome = run_sweep(spec, tmp_path / "out", client, runs, on_result=kill_victim)
    victim.wait(timeout=PATIENCE_S)
    assert in_flight[0], "the killed worker had no run in flight"
    killed = {k.removeprefix("pmsg-nmpc-run-") for k in in_flight[0]}
    assert held.read_text() in killed
    assert not outcome.lost
    rows = read_rows(tmp_path / "out")
    assert sorted(r["key"] for r in rows) == sorted(p.key for p in runs)  # once each
    done_by = {r["key"]: r["worker"] for r in rows}
    assert all(done_by[k] != victim_address for k in killed)  # retried elsewhere
    assert victim_address not in done_by.values()
    # the scheduler has let the victim go (it gave its runs to the others): the next test
    # reaches live workers only
    deadline = time.monotonic() + PATIENCE_S
    while victim_address in client.scheduler_info()["workers"]:
        assert time.monotonic() < deadline, "the scheduler still lists the killed worker"
        time.sleep(0.1)


def test_cli_sweep_and_report(cluster, tmp_path, capsys, monkeypatch):
    address, _, _ = cluster
    path = short_sweep(tmp_path, powers=(45,))
    out = tmp_path / "out"
    monkeypatch.setattr(sys, "argv", ["pmsg-nmpc", "sweep", str(path), "--out", str(out),
                                      "--scheduler", address])  # fmt: skip
    from pmsg_nmpc.cli import main

    try:
        main()
    except SystemExit as end:
        assert end.code in (0, None)
    captured = capsys.readouterr()
    assert "2 points, 2 runs" in captured.err
    assert "2 runs computed" in captured.err
    assert "nmpc" in captured.out and "pi-mtpa" in captured.out
    assert len(read_rows(out)) == 2 and (out / "sweep.json").is_file()
    monkeypatch.setattr(sys, "argv", ["pmsg-nmpc", "sweep-report", str(out)])
    try:
        main()
    except SystemExit as end:
        assert end.code in (0, None)
    assert "pi-mtpa" in capsys.readouterr().out
    result = run_cli(["sweep-report", tmp_path], capsys, monkeypatch)
    assert_one_line_error(result, "not a sweep folder")


def test_a_flux_map_is_read_from_its_scenario_files_folder(tmp_path, monkeypatch):
    """A base's relative ``flux_map`` names a file beside the base, as loading the base
    alone does, wherever the sweep file and the working directory are."""
    from importlib import resources

    maps = resources.files("pmsg_nmpc.sim.scenarios") / "maps" / "bmw_i3_fit.csv"
    fault = resources.files("pmsg_nmpc.sim.scenarios") / "faults" / "saturated_flux_map.toml"
    (tmp_path / "machine").mkdir()
    (tmp_path / "machine" / "map.csv").write_text(maps.read_text())
    base = fault.read_text().replace("../maps/bmw_i3_fit.csv", "map.csv")
    assert 'flux_map = "map.csv"' in base
    (tmp_path / "machine" / "base.toml").write_text(base)
    (tmp_path / "studies").mkdir()
    for name, base_name in (
        ("own.toml", "../machine/base.toml"),
        ("shipped.toml", "faults/saturated_flux_map"),
    ):
        (tmp_path / "studies" / name).write_text(
            f'name = "m"\nbase = "{base_name}"\n[grid]\n"load.1.bus_power_kw" = [50.0, 60.0]\n'
        )
    monkeypatch.chdir(tmp_path)  # neither the sweep's nor the base's folder
    for name in ("own.toml", "shipped.toml"):
        points = expand(load_sweep(tmp_path / "studies" / name))
        assert len(points) == 2
        for point in points:
            assert type(point.scenario.plant_saturation).__name__ == "FluxMap"
