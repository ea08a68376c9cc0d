"""report.html opened in a real headless chromium, driven over its DevTools protocol, with
the network off: a simulate (averaged, and switching with its PWM waveform), a compare,
a sweep and a stability folder, each built small (short runs). Each page must load
without a JavaScript error or a request beyond its own file; every plot must carry its
traces with the right number of points and the axis units; the verdict shown must be
the one in the folder's files; and a screenshot of the bus-voltage plot must show the
bus trace where the data put it.

Tolerances: screenshot positions within 2 px (a 1.5 px line, antialiased, rounds to a
pixel either way), 3 px for the instant of the dip (the trace falls steeply there: a
neighbouring sample is a pixel away). Values read back from the page equal the data to
float32's precision (how they are sent: within one float32 step, since the CSV's 9
digits round the value first).

Without chromium the browser tests skip, except in CI (CI set), where they fail: .ci/run
installs chromium.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pmsg_nmpc.cli import app
from pmsg_nmpc.io.report import (
    BUCKETS,
    KEEP_AFTER_S,
    KEEP_BEFORE_S,
    display_indices,
    keep_windows,
    read_timeseries,
)

CHROMIUM = next(
    (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None
)
BUS_BLUE = (31, 119, 180)  # the bus trace's colour, #1f77b4


# -- a DevTools-protocol client --------------------------------------------------------


class Browser:
    """One headless chromium with one page, driven over the DevTools protocol."""

    def __init__(self, width: int = 1280, height: int = 900) -> None:
        import websocket

        self.profile = tempfile.mkdtemp(prefix="pmsg-nmpc-chromium-")
        self.proc = subprocess.Popen(
            [
                CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                "--remote-debugging-port=0", "--remote-allow-origins=*",
                f"--user-data-dir={self.profile}", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update",
                "--host-resolver-rules=MAP * ~NOTFOUND", f"--window-size={width},{height}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        port_file = Path(self.profile) / "DevToolsActivePort"
        end = time.monotonic() + 30
        while not (port_file.is_file() and port_file.read_text().count("\n") >= 1):
            if time.monotonic() > end or self.proc.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t["type"] == "page"]
        self.ws = websocket.create_connection(
            pages[0]["webSocketDebuggerUrl"], timeout=60, suppress_origin=True
        )
        self.next_id = 0
        self.events: list[dict] = []
        for domain in ("Page", "Runtime", "Network", "Log"):
            self.call(f"{domain}.enable")
        self.call("Network.emulateNetworkConditions", offline=True, latency=0,
                  downloadThroughput=-1, uploadThroughput=-1)  # fmt: skip
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                  deviceScaleFactor=1, mobile=False)  # fmt: skip

    def close(self) -> None:
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)

    def call(self, method: str, **params: object) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)

    def js(self, expression: str) -> object:
        result = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def open(self, path: Path, timeout: float = 60.0) -> float:
        """Load ``path`` and wait until every plot is drawn; the wall time (s)."""
        self.events.clear()
        start = time.perf_counter()
        navigated = self.call("Page.navigate", url=path.resolve().as_uri())
        if navigated.get("errorText"):
            raise AssertionError(f"{path}: {navigated['errorText']}")
        end = time.monotonic() + timeout
        while True:
            state = self.js(
                "document.readyState === 'complete' && document.body"
                " ? (document.body.dataset.error || document.body.dataset.ready || '') : ''"
            )
            if state == "true":
                return time.perf_counter() - start
            if state:
                raise AssertionError(f"the page failed: {state}")
            if time.monotonic() > end:
                raise AssertionError(f"{path}: not drawn within {timeout} s")
            time.sleep(0.05)

    def wait_for(self, expression: str, timeout: float = 10.0) -> object:
        """Poll ``expression`` until it is truthy; its value."""
        end = time.monotonic() + timeout
        while not (value := self.js(expression)):
            if time.monotonic() > end:
                raise AssertionError(f"not within {timeout} s: {expression}")
            time.sleep(0.05)
        return value

    def errors(self) -> list[str]:
        """JavaScript exceptions and error messages since the page was opened."""
        self.call("Runtime.evaluate", expression="0")  # collect the events queued so far
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append(json.dumps(p["exceptionDetails"])[:500])
            elif m == "Runtime.consoleAPICalled" and p["type"] in ("error", "assert"):
                out.append(json.dumps(p["args"])[:500])
            elif m == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(p["entry"]["text"])
        return out

    def requests(self) -> list[str]:
        return [
            e["params"]["request"]["url"]
            for e in self.events
            if e.get("method") == "Network.requestWillBeSent"
        ]

    def screenshot(self, x: float, y: float, width: float, height: float):
        from PIL import Image

        shot = self.call(
            "Page.captureScreenshot",
            format="png",
            captureBeyondViewport=True,
            clip={"x": x, "y": y, "width": width, "height": height, "scale": 1},
        )
        return Image.open(io.BytesIO(base64.b64decode(shot["data"]))).convert("RGB")

    def click(self, x: float, y: float, hovered: str | None = None) -> None:
        """A real mouse click at (x, y) in the viewport; with ``hovered``, after that
        expression is truthy (plotly finds the point under the mouse on the move)."""
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        if hovered is not None:
            self.wait_for(hovered)
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                      clickCount=1)  # fmt: skip


@pytest.fixture(scope="module")
def browser():
    try:
        import websocket  # noqa: F401
    except ImportError:
        websocket = None
    if CHROMIUM is None or websocket is None:
        what = "chromium" if CHROMIUM is None else "the websocket-client package"
        if os.environ.get("CI"):
            pytest.fail(f"{what} is needed for the report tests (.ci/run installs chromium)")
        pytest.skip(f"{what} is not installed")
    b = Browser()
    try:
        yield b
    finally:
        b.close()


# -- the folders -----------------------------------------------------------------------


def cli(*args: str, codes: tuple[int, ...] = (0,)) -> None:
    """Run a command; its exit status must be one of ``codes``."""
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code in codes, result.output


# a sweep's report lists runs that fail their requirements: exit status 1 or 0 alike
SWEEP_REPORT_CODES = (0, 1)


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "sim"
    cli("simulate", "case1", "--duration", "0.06", "--no-plots", "--out", str(out))
    return out


@pytest.fixture(scope="module")
def compare_folder(tmp_path_factory) -> Path:
    from pmsg_nmpc.sim.scenarios import __file__ as shipped

    base = tmp_path_factory.mktemp("report")
    text = (Path(shipped).parent / "case1.toml").read_text()
    scenario = base / "short.toml"
    scenario.write_text(text.replace("duration_s = 0.1", "duration_s = 0.06"))
    out = base / "compare"
    cli("compare", str(scenario), "--controllers", "nmpc,pi-mtpa", "--report-only",
        "--out", str(out))  # fmt: skip
    return out


SWEEP = """
name = "tiny"
base = "case1"
[set]
duration_s = 0.02
"load.1.t_s" = 0.01
"nmpc.deadline_share" = 0.0
[grid]
"speed.speed_rpm" = [5000, 9000]
"load.1.bus_power_fraction" = [0.5, 0.9, 1.3]
[report]
kind = "map"
"""


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory) -> Path:
    """A map sweep of 6 short runs (3 of them trip) on an in-process Dask cluster."""
    from distributed import Client

    from pmsg_nmpc.sweep.run import plan, run_sweep
    from pmsg_nmpc.sweep.spec import load_sweep

    base = tmp_path_factory.mktemp("report")
    (base / "tiny.toml").write_text(SWEEP)
    spec = load_sweep(base / "tiny.toml")
    points, runs = plan(spec, None)
    out = base / "sweep"
    with Client(processes=False, n_workers=1, threads_per_worker=1,
                dashboard_address=None) as client:  # fmt: skip
        run_sweep(spec, out, client, runs, points)
    cli("sweep-report", str(out), codes=SWEEP_REPORT_CODES)
    return out


# -- what every page must show ---------------------------------------------------------


def plots_of(browser: Browser) -> dict:
    """Every plot on the page: its traces (name, points, first values) and axis titles."""
    return browser.js(
        """(() => {
      const out = {};
      for (const gd of document.querySelectorAll('.plot')) {
        const L = gd._fullLayout, axes = {};
        for (const k of Object.keys(L)) if (/^[xy]axis\\d*$/.test(k)) axes[k] = L[k].title.text;
        out[gd.id] = {
          axes,
          traces: gd._fullData.map((t) => ({
            name: t.name, n: t._length, meta: t.meta || null,
            x: Array.from(t.x || []), y: Array.from(t.y || []),
            marker: t.marker ? {cmin: t.marker.cmin, cmax: t.marker.cmax} : null,
            customdata: Array.from(t.customdata || []),
          })),
        };
      }
      return out;
    })()"""
    )


def assert_loaded_clean(browser: Browser, folder: Path) -> None:
    """No JavaScript error, and no request but the page's own file."""
    assert browser.errors() == []
    own = (folder / "report.html").resolve().as_uri()
    assert browser.requests() == [own]
    assert "<script src" not in (folder / "report.html").read_text()


def assert_float32_equal(shown, data, name: str = "") -> None:
    """The page's values are the data as float32 (one float32 step: the CSV's 9 digits
    rounded the value before)."""
    np.testing.assert_array_max_ulp(
        np.asarray(shown, dtype=np.float32), np.asarray(data, dtype=np.float32), maxulp=1
    )


UNITS = {  # each time plot's y-axis titles
    "plot-bus": ["v_dc (V)"],
    "plot-currents": ["current (A)"],
    "plot-duties": ["duty (-)"],
    "plot-power": ["P_e (kW)", "T_e (N·m)"],
    "plot-phase": ["current (A)"],
}


def test_simulate_report(browser, sim_folder):
    browser.open(sim_folder / "report.html")
    assert_loaded_clean(browser, sim_folder)
    metrics = json.loads((sim_folder / "metrics.json").read_text())
    data = read_timeseries(sim_folder / "timeseries.csv")
    n = len(data["t_s"])
    assert n == 2400  # 60 ms at 25 µs: fewer than 2 BUCKETS, so every sample is shown
    # the verdict and the requirements as metrics.json has them
    shown = browser.js("document.getElementById('verdict').dataset.passed")
    assert shown == str(metrics["verdict"]["passed"]).lower()
    rows = browser.js(
        "Array.from(document.querySelectorAll('#requirements tbody tr'))"
        ".map((r) => [r.cells[0].textContent, r.cells[1].textContent])"
    )
    checks = metrics["verdict"]["checks"]
    assert rows == [[c["name"], "pass" if c["passed"] else "FAIL"] for c in checks]
    plots = plots_of(browser)
    assert set(plots) == {*UNITS, "plot-circle"}
    for pid, titles in UNITS.items():
        axes = plots[pid]["axes"]
        assert axes["xaxis"] == "time (ms)", pid
        assert [axes[k] for k in sorted(axes) if k.startswith("yaxis")] == titles, pid
    assert plots["plot-circle"]["axes"] == {"xaxis": "i_d (A)", "yaxis": "i_q (A)"}
    traces = {pid: {t["name"]: t for t in p["traces"]} for pid, p in plots.items()}
    expected = {
        "plot-bus": {"v_dc": "v_dc_V"},
        "plot-currents": {"i_d": "i_d_A", "i_q": "i_q_A", "i_d*": "i_d_ref_A", "i_q*": "i_q_ref_A"},
        "plot-duties": {"d_d": "d_d", "d_q": "d_q"},
        "plot-power": {"T_e": "torque_Nm"},
        "plot-phase": {"i_a": "i_a_A", "i_b": "i_b_A", "i_c": "i_c_A"},
        "plot-circle": {"i_dq": "i_q_A"},
    }
    for pid, names in expected.items():
        for name, column in names.items():
            t = traces[pid][name]
            assert t["n"] == n, (pid, name)
            assert_float32_equal(t["y"], data[column], name)
    np.testing.assert_allclose(traces["plot-bus"]["v_dc"]["x"], 1e3 * data["t_s"], rtol=1e-12)
    assert_float32_equal(traces["plot-power"]["P_e"]["y"], 1e-3 * data["p_e_W"])
    for name in ("v*", "bounds", "|d| = 1"):  # references and bounds: two-point lines
        pid = "plot-duties" if name.startswith("|d|") else "plot-bus"
        assert traces[pid][name]["n"] == 2
    v_ref = json.loads((sim_folder / "manifest.json").read_text())["run"]["scenario"]["bus"]
    assert traces["plot-bus"]["v*"]["y"] == [v_ref["v_ref"]] * 2
    assert_bus_trace_where_the_data_put_it(browser, data)


def assert_bus_trace_where_the_data_put_it(browser: Browser, data: dict) -> None:
    """Screenshot the bus plot; the bus trace's blue pixels must span the rows of the
    data's min and max v_dc and the columns of its first and last sample, with the
    lowest pixel at the instant of the dip."""
    box = browser.js(
        """(() => {
      const gd = document.getElementById('plot-bus'), r = gd.getBoundingClientRect();
      const s = gd._fullLayout._size, L = gd._fullLayout;
      return {x: r.left + window.scrollX, y: r.top + window.scrollY, w: r.width, h: r.height,
              l: s.l, t: s.t, pw: s.w, ph: s.h, xr: L.xaxis.range, yr: L.yaxis.range};
    })()"""
    )
    img = np.asarray(browser.screenshot(box["x"], box["y"], box["w"], box["h"])).astype(int)
    l, t, pw, ph = (round(box[k]) for k in ("l", "t", "pw", "ph"))
    area = img[t : t + ph, l : l + pw]  # the plot area only: not the legend's sample
    blue = np.abs(area - np.array(BUS_BLUE)).sum(axis=2) < 60
    rows, cols = np.nonzero(blue)
    assert rows.size > 100, "no bus trace in the screenshot"
    (x0, x1), (y0, y1) = box["xr"], box["yr"]
    t_ms, v = 1e3 * data["t_s"], data["v_dc_V"]

    def px(tm: float) -> float:
        return (tm - x0) / (x1 - x0) * pw

    def py(volts: float) -> float:
        return (y1 - volts) / (y1 - y0) * ph

    assert abs(rows.min() - py(v.max())) <= 2
    assert abs(rows.max() - py(v.min())) <= 2
    assert abs(cols.min() - px(t_ms[0])) <= 2
    assert abs(cols.max() - px(t_ms[-1])) <= 2
    lowest = cols[rows == rows.max()]
    assert abs(np.median(lowest) - px(t_ms[np.argmin(v)])) <= 3


def test_compare_report(browser, compare_folder):
    browser.open(compare_folder / "report.html")
    assert_loaded_clean(browser, compare_folder)
    comparison = json.loads((compare_folder / "comparison.json").read_text())
    rows = comparison["controllers"]
    passed = all(r["passed"] for r in rows)
    assert browser.js("document.getElementById('verdict').dataset.passed") == str(passed).lower()
    shown = browser.js(
        "Array.from(document.querySelectorAll('#requirements tbody tr'))"
        ".map((r) => [r.cells[0].textContent, r.cells[1].textContent])"
    )
    assert shown == [[r["controller"], "pass" if r["passed"] else "FAIL"] for r in rows]
    plots = plots_of(browser)
    for r in rows:  # every controller overlaid, every sample of its run
        name = r["controller"]
        data = read_timeseries(compare_folder / f"timeseries_{name}.csv")
        n = len(data["t_s"])
        bus = [t for t in plots["plot-bus"]["traces"] if t["name"] == name]
        assert len(bus) == 1 and bus[0]["n"] == n
        assert_float32_equal(bus[0]["y"], data["v_dc_V"])
        assert min(bus[0]["y"]) == pytest.approx(r["v_dc_min_V"], abs=1e-4)
        for pid in ("plot-currents", "plot-duties", "plot-power", "plot-circle"):
            mine = [t for t in plots[pid]["traces"] if t["name"].startswith(name)]
            assert mine and all(t["n"] == n for t in mine), pid
    assert plots["plot-currents"]["axes"]["yaxis2"] == "i_q (A)"
    # zooming one time plot zooms them all
    browser.js(
        "Plotly.relayout(document.getElementById('plot-bus'), {'xaxis.range': [40, 43]})"
        ".then(() => true)"
    )
    ranges = (
        "['plot-currents', 'plot-duties', 'plot-power']"
        ".map((id) => document.getElementById(id)._fullLayout.xaxis.range)"
    )
    browser.wait_for(f"JSON.stringify({ranges}) === '[[40,43],[40,43],[40,43]]'")
    assert browser.js(ranges) == [[40, 43]] * 3
    assert browser.errors() == []


def test_sweep_report(browser, sweep_folder):
    from pmsg_nmpc.sweep.report import current_rows

    browser.open(sweep_folder / "report.html")
    assert_loaded_clean(browser, sweep_folder)
    _, rows = current_rows(sweep_folder)
    statuses = [r["status"] for r in rows]
    assert "ok" in statuses and "tripped" in statuses  # the sweep has both
    # the verdict: every run meets its requirements, as the rows' verdict.passed say
    met = sum(r["verdict.passed"] is True for r in rows)
    passed = browser.js("document.getElementById('verdict').dataset.passed")
    assert passed == str(met == len(rows)).lower() == "false"  # a tripped run fails
    text = browser.js("document.getElementById('verdict').textContent")
    assert text.startswith(f"{met} of {len(rows)} runs meet their requirements")
    plots = plots_of(browser)
    assert set(plots) == {"map-dip_V", "map-settling_ms", "map-i_abs_max_A",
                          "map-copper_loss_J", "map-status"}  # fmt: skip
    dip = {t["name"]: t for t in plots["map-dip_V"]["traces"]}
    ok = [r for r in rows if r["status"] == "ok"]
    # the colour scale spans the ok runs only; tripped runs are a category of their own
    assert dip["value"]["n"] == len(ok)
    assert sorted(dip["value"]["customdata"]) == sorted(r["point"] for r in ok)
    assert dip["value"]["marker"]["cmin"] == pytest.approx(min(r["dip_V"] for r in ok))
    assert dip["value"]["marker"]["cmax"] == pytest.approx(max(r["dip_V"] for r in ok))
    tripped = [r["point"] for r in rows if r["status"] == "tripped"]
    assert sorted(dip["tripped"]["customdata"]) == sorted(tripped)
    assert plots["map-dip_V"]["axes"]["xaxis"] == "speed.speed_rpm"
    assert plots["map-dip_V"]["axes"]["yaxis"] == "load.1.bus_power_kw"
    shown = browser.js(
        "Array.from(document.querySelectorAll('#runs tbody tr'))"
        ".map((r) => [r.id, r.cells[2].textContent])"
    )
    assert sorted(shown) == sorted([f"run-{r['point']}", r["status"]] for r in rows)
    # a click on a tripped run's point shows its row
    target = tripped[0]
    where = browser.js(
        f"""(() => {{
      const gd = document.getElementById('map-dip_V');
      gd.scrollIntoView({{block: 'center'}});
      const L = gd._fullLayout, t = gd._fullData.find((d) => d.name === 'tripped');
      const k = Array.from(t.customdata).indexOf({target});
      const r = gd.getBoundingClientRect();
      return [r.left + L._size.l + L.xaxis.l2p(t.x[k]), r.top + L._size.t + L.yaxis.l2p(t.y[k])];
    }})()"""
    )
    browser.click(*where, hovered="!!document.getElementById('map-dip_V')._hoverdata")
    assert browser.wait_for("window.lastClickedRun") == target
    assert browser.js("Array.from(document.querySelectorAll('tr.hit')).map((r) => r.id)") == [
        f"run-{target}"
    ]
    assert browser.errors() == []


def test_switching_report_has_the_pwm_waveform(browser, tmp_path):
    out = tmp_path / "pwm"
    cli("simulate", "case1", "--model", "switching", "--duration", "0.045", "--waveform",
        "--no-plots", "--out", str(out))  # fmt: skip
    browser.open(out / "report.html")
    assert_loaded_clean(browser, out)
    wf = read_timeseries(out / "waveform.csv")
    n = len(wf["t_s"])
    assert 100 < n <= 2 * BUCKETS  # the 2 ms window: every switching interval shown
    plots = plots_of(browser)
    assert plots["plot-pwm"]["axes"] == {"xaxis": "time (ms)", "yaxis": "current (A)"}
    traces = {t["name"]: t for t in plots["plot-pwm"]["traces"]}
    for p in "abc":
        assert traces[f"i_{p} (PWM)"]["n"] == n
        assert_float32_equal(traces[f"i_{p} (PWM)"]["y"], wf[f"i_{p}_A"], p)
    np.testing.assert_allclose(traces["i_a (PWM)"]["x"], 1e3 * wf["t_s"], rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def long_sim_folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "long"
    cli("simulate", "case1", "--duration", "0.3", "--no-plots", "--out", str(out))
    return out


def test_a_long_run_is_shown_as_its_envelope(browser, long_sim_folder):
    browser.open(long_sim_folder / "report.html")
    assert_loaded_clean(browser, long_sim_folder)
    data = read_timeseries(long_sim_folder / "timeseries.csv")
    t_ms = 1e3 * data["t_s"]
    assert len(t_ms) == 12_000 > 2 * BUCKETS  # decimated
    plots = plots_of(browser)
    traces = {(pid, t["name"]): t for pid, p in plots.items() for t in p["traces"]}
    event_ms = 40.0
    for (pid, name), column in {
        ("plot-bus", "v_dc"): "v_dc_V",
        ("plot-currents", "i_d"): "i_d_A",
        ("plot-currents", "i_q"): "i_q_A",
        ("plot-duties", "d_q"): "d_q",
    }.items():
        tr = traces[(pid, name)]
        x = np.asarray(tr["x"])
        assert tr["n"] == len(x) < len(t_ms)
        # every point shown is a recorded sample (to 1 ns: the CSV's 9 digits of t_s)
        k = np.searchsorted(t_ms, x - 1e-6)
        np.testing.assert_allclose(t_ms[k], x, rtol=0, atol=1e-6)
        assert_float32_equal(tr["y"], data[column][k], name)
        y = data[column]
        # no peak lost (the values, not the samples: the CSV's 9 digits make ties)
        assert_float32_equal([min(tr["y"]), max(tr["y"])], [y.min(), y.max()], name)
        window = np.flatnonzero(
            (t_ms >= event_ms - 1e3 * KEEP_BEFORE_S) & (t_ms <= event_ms + 1e3 * KEEP_AFTER_S)
        )
        assert np.isin(window, k).all()  # every sample around the load step


def test_a_ten_second_switching_sized_report_stays_under_5_MB(sim_folder):
    # A run of the size of a 10 s switching run (400 000 samples of every column), with
    # noise on every column so that no bucket's min and max coincide: the largest
    # envelope. benchmarks/report_open.py measures a real such run.
    from pmsg_nmpc.io.report import render, simulate_page
    from pmsg_nmpc.sim.result import TIMESERIES_COLUMNS

    run = json.loads((sim_folder / "manifest.json").read_text())["run"]
    metrics = json.loads((sim_folder / "metrics.json").read_text())
    rng = np.random.default_rng(0)
    n = 400_000
    columns = {name: rng.normal(size=n) for name in TIMESERIES_COLUMNS}
    columns["t_s"] = np.arange(n) * 25e-6
    columns["v_dc_V"] += 540.0
    page = render(simulate_page(run, metrics, columns)).encode()
    assert len(page) <= 5_000_000, len(page)


# -- decimation (no browser) -----------------------------------------------------------


def test_display_indices_keep_every_extreme_and_the_windows():
    rng = np.random.default_rng(1)
    t = np.arange(400_000) * 25e-6  # 10 s at 25 µs
    y = np.cumsum(rng.normal(size=t.size))
    y[123_457] = 1e6  # a one-sample spike
    z = rng.normal(size=t.size)
    z[5000:5100] = np.nan
    events = [2.0, 7.5]
    idx = display_indices(t, [y, z], keep_windows(events))
    assert np.all(np.diff(idx) > 0) and idx[0] == 0 and idx[-1] == t.size - 1
    assert 123_457 in idx
    size = -(-t.size // BUCKETS)
    for k in range(0, t.size, size):  # each bucket's min and max of each series kept
        for series in (y, z):
            part = series[k : k + size]
            if np.isfinite(part).any():
                assert k + np.nanargmin(part) in idx and k + np.nanargmax(part) in idx
    for e in events:  # every sample within the window around an event
        inside = np.flatnonzero((t >= e - KEEP_BEFORE_S) & (t <= e + KEEP_AFTER_S))
        assert np.isin(inside, idx).all()
    window = round((KEEP_BEFORE_S + KEEP_AFTER_S) / 25e-6) + 1
    assert idx.size <= 5 * BUCKETS + 1 + 2 * window
    short = np.arange(3000) * 25e-6
    assert np.array_equal(display_indices(short, [short]), np.arange(3000))


def test_envelope_traces_follow_the_requirement():
    from pmsg_nmpc.io.report import envelope_traces

    poly = [[0.0, 20.0], [10.0, 8.0], [20.0, 5.0]]
    scenario = {
        "bus": {"v_ref": 540.0},
        "load": {"segments": [[0.0, {}], [0.04, {}], [0.07, {}]]},
        "requirements": {"envelope_upper_V": poly, "envelope_lower_V": []},
    }
    traces = envelope_traces(scenario, 100.0)
    assert len(traces) == 2  # one per event, the upper envelope only

    def values(tr: dict, key: str) -> np.ndarray:
        b = base64.b64decode(tr[key]["bdata"])
        return np.frombuffer(b, dtype="<f8" if tr[key]["dtype"] == "f8" else "<f4")

    x, y = values(traces[0], "x"), values(traces[0], "y")
    # 40 ms: 20 V above, 50 ms: 8 V, 60 ms: 5 V, held to the next event at 70 ms
    assert list(x) == [40.0, 50.0, 60.0, 70.0]
    assert list(y) == [560.0, 548.0, 545.0, 545.0]
    x, y = values(traces[1], "x"), values(traces[1], "y")
    assert list(x) == [70.0, 80.0, 90.0, 100.0] and list(y) == [560.0, 548.0, 545.0, 545.0]
    # a run with one load level has no event, so no envelope (and no error)
    one_level = {**scenario, "load": {"segments": [[0.0, {}]]}}
    assert envelope_traces(one_level, 100.0) == []


def test_report_of_a_folder_without_one_is_listed_in_its_manifest(sim_folder, tmp_path):
    from pmsg_nmpc.io.result_files import verify_result_folder

    folder = tmp_path / "copy"
    shutil.copytree(sim_folder, folder)
    cli(
        "simulate", "case1", "--duration", "0.02", "--no-plots", "--no-report", "--out", str(folder)
    )
    assert not (folder / "report.html").exists()
    cli("report", str(folder))
    assert (folder / "report.html").is_file()
    assert verify_result_folder(folder) == []
    result = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2 and "not a pmsg-nmpc result folder" in result.output


def test_sweep_report_without_and_then_with_the_report(sweep_folder, tmp_path):
    folder = tmp_path / "sweep"
    shutil.copytree(sweep_folder, folder)
    (folder / "report.html").unlink()
    cli("sweep-report", str(folder), "--no-report", codes=SWEEP_REPORT_CODES)
    assert not (folder / "report.html").exists() and (folder / "map_dip_V.png").is_file()
    cli("report", str(folder))
    page = (folder / "report.html").read_text()
    assert page == (sweep_folder / "report.html").read_text()  # the same rows, the same page


def test_a_run_without_samples_has_a_report_without_plots(sim_folder):
    from pmsg_nmpc.io.report import render, simulate_page
    from pmsg_nmpc.sim.result import TIMESERIES_COLUMNS

    run = json.loads((sim_folder / "manifest.json").read_text())["run"]
    metrics = {"simulated_s": 0.0, "trips": [], "verdict": {"passed": False, "checks": [
        {"name": "run", "passed": False, "margin": None, "unit": "", "at_s": None,
         "detail": "no samples recorded"}]}}  # fmt: skip
    page = simulate_page(run, metrics, {name: np.zeros(0) for name in TIMESERIES_COLUMNS})
    assert page.plots == [] and page.passed is False
    text = render(page)
    assert 'data-passed="false"' in text and "requirements failed: run" in text


def test_stability_report(browser, tmp_path):
    out = tmp_path / "stability"
    cli("stability", "case1", "--no-plots", "--out", str(out))
    cli("report", str(out))
    browser.open(out / "report.html")
    assert_loaded_clean(browser, out)
    summary = json.loads((out / "stability.json").read_text())
    stable = all(lv["stable"] for lv in summary["levels"])
    assert browser.js("document.getElementById('verdict').dataset.passed") == str(stable).lower()
    shown = browser.js(
        "Array.from(document.querySelectorAll('#levels tbody tr'))"
        ".map((r) => r.cells[5].textContent)"
    )
    assert shown == ["yes" if lv["stable"] else "no" for lv in summary["levels"]]
    plots = plots_of(browser)
    for pid, name, prefixes in (("plot-zout", "impedance.csv", ("Z_out", "Z_in")),
                                ("plot-loop", "loop_gain.csv", ("loop gain",))):  # fmt: skip
        data = read_timeseries(out / name)
        assert plots[pid]["axes"] == {
            "xaxis": "frequency (Hz)", "yaxis": "magnitude (dB)", "yaxis2": "phase (°)"
        }  # fmt: skip
        for level in range(len(summary["levels"])):
            n = int(np.sum(data["level"] == level))
            for prefix in prefixes:
                mine = [t for t in plots[pid]["traces"] if t["name"] == f"{prefix}, level {level}"]
                assert [t["n"] for t in mine] == [n, n], (pid, prefix, level)
    modes = read_timeseries(out / "modes.csv")
    poles = {t["name"]: t for t in plots["plot-poles"]["traces"]}
    for level in range(len(summary["levels"])):
        sel = modes["level"] == level
        assert_float32_equal(poles[f"level {level}"]["x"], modes["z_real"][sel])


def test_a_run_without_a_scenario_gets_every_column_plotted(browser, tmp_path):
    # a grid's run: its manifest names the grid, not a scenario; `report` still plots
    # every column of its time series, one plot per unit
    out = tmp_path / "grid"
    cli("simulate", "microgrid/aircraft", "--duration", "0.02", "--no-plots", "--report-only",
        "--out", str(out))  # fmt: skip
    cli("report", str(out))
    browser.open(out / "report.html")
    assert_loaded_clean(browser, out)
    metrics = json.loads((out / "metrics.json").read_text())
    shown = browser.js("document.getElementById('verdict').dataset.passed")
    assert shown == str(metrics["verdict"]["passed"]).lower()
    data = read_timeseries(out / "timeseries.csv")
    plots = plots_of(browser)
    traces = {t["name"]: (pid, t) for pid, p in plots.items() for t in p["traces"]}
    assert set(traces) == set(data) - {"t_s"}  # every column, once
    for name, (pid, t) in traces.items():
        assert t["n"] == len(data["t_s"]), name
        assert plots[pid]["axes"]["xaxis"] == "time (ms)"
        if name.endswith("_V"):
            assert plots[pid]["axes"]["yaxis"] == "voltage (V)"
            assert_float32_equal(t["y"], data[name], name)
