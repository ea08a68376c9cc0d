"""report.html: one self-contained page per result folder, to open offline, zoom and share.

A report holds what the folder holds, in one file that any current browser opens without
a network: the scenario as run (from the manifest), the verdict and each requirement
with its worst margin, the metrics, and interactive plots (plotly.js) of the time series,
zoomable, with hover values and legend toggles, the time plots linked (zooming one
zooms them all). ``docs/reports.md`` describes a report.

- plotly.js is embedded gzip-compressed in base64 (4.8 MB as text, 2.3 MB so) and
  unpacked by the browser's own ``DecompressionStream``; the data are base64 typed
  arrays (time float64, values float32). Nothing is loaded from anywhere.
- Long runs are decimated for display (:func:`display_indices`): every sample within
  ``KEEP_BEFORE_S`` before to ``KEEP_AFTER_S`` after each load event and trip, elsewhere
  the smallest and largest sample of each of ``BUCKETS`` buckets (a min/max envelope,
  so no peak is lost). Every displayed point is a recorded sample.

A page is built by a page builder ``(folder, manifest) -> Page`` chosen by the folder's
kind (``manifest.json``'s ``kind``, or ``sweep`` for a sweep folder): this module has
those of ``simulate`` and ``compare`` (:data:`PAGE_BUILDERS`); a new kind of folder
adds a builder and one entry where ``pmsg-nmpc report`` collects them.
"""

from __future__ import annotations

import base64
import functools
import gzip
import hashlib
import html
import itertools
import json
import os
import secrets
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.io.result_files import plain_json, write_csv
from pmsg_nmpc.sim.result import SimResult, timeseries_columns

if TYPE_CHECKING:
    from pmsg_nmpc.sim.scenario import Scenario

REPORT = "report.html"
BUCKETS = 2000  # min/max buckets over a whole run: ≤ 4000 points a trace outside windows
KEEP_BEFORE_S = 2e-3  # every sample from 2 ms before ...
KEEP_AFTER_S = 10e-3  # ... to 10 ms after each load event and trip
TIME_AXIS = "time (ms)"
# the runs of a comparison: none of them red or green, the colours of bounds and v*
COLORS = ("#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")


# -- the page --------------------------------------------------------------------------


@dataclass(frozen=True)
class Plot:
    """One plotly figure: ``data`` (traces) and ``layout`` as plotly.js takes them;
    ``time`` links its x axis (ms) with the other time plots."""

    id: str
    data: list[dict]
    layout: dict
    time: bool = True
    size: str = ""  # a CSS class: "tall", "square"


@dataclass(frozen=True)
class Page:
    """What a report shows: a title, a line under it, the verdict (``passed`` None: no
    verdict), HTML sections (tables) before and after the plots, the plots, and extra
    JavaScript run once every plot is drawn (``gds`` maps a plot id to its element)."""

    title: str
    subtitle: str
    passed: bool | None
    verdict_text: str
    before: list[str] = field(default_factory=list)
    plots: list[Plot] = field(default_factory=list)
    after: list[str] = field(default_factory=list)
    script: str = ""


@functools.cache
def _plotly_js_gz_b64() -> str:
    """plotly.js as the page embeds it, kept in the cache folder per plotly version:
    compressing its 4.8 MB costs ≈ 50 ms of CPU, which every report paid."""
    from pmsg_nmpc.native.disk_cache import cached

    def compress() -> str:
        from plotly.offline import get_plotlyjs

        return base64.b64encode(gzip.compress(get_plotlyjs().encode(), 1, mtime=0)).decode()

    return cached("plotly_js", (), compress, (), libraries=("plotly",))


_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 0 auto; max-width: 1400px;
       padding: 0 16px 40px; color: #222; }
h1 { font-size: 22px; margin: 16px 0 2px; } h2 { font-size: 17px; margin: 22px 0 6px; }
.sub { color: #555; margin: 0 0 10px; }
#verdict { padding: 8px 12px; border-radius: 4px; font-weight: 600; font-size: 16px; }
#verdict.pass { background: #e3f4e3; color: #14541b; }
#verdict.fail { background: #fbe3e1; color: #8a1c12; }
#verdict.none { background: #eee; color: #444; }
table { border-collapse: collapse; margin: 4px 0; }
td, th { border-bottom: 1px solid #ddd; padding: 3px 10px; text-align: left;
         vertical-align: top; }
th { background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.fail td { color: #8a1c12; font-weight: 600; }
tr.hit td { background: #fff3b0; }
.plot { width: 100%; height: 340px; }
.plot.tall { height: 480px; } .plot.square { height: 480px; max-width: 560px; }
details > summary { cursor: pointer; margin: 6px 0; }
.scroll { max-height: 420px; overflow: auto; }
"""

_LOADER = """
(async function () {
  const timings = window.reportTimings = {};
  try {
    const text = atob(document.getElementById('plotly-gz').textContent.trim());
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) bytes[i] = text.charCodeAt(i);
    const unzipped = new Blob([bytes]).stream().pipeThrough(new DecompressionStream('gzip'));
    const js = document.createElement('script');
    js.textContent = await new Response(unzipped).text();
    document.head.appendChild(js);
    timings.plotlyLoaded = performance.now();
    const spec = JSON.parse(document.getElementById('report-data').textContent);
    const gds = {}, linked = [];
    for (const p of spec.plots) {
      const gd = document.getElementById(p.id);
      await Plotly.newPlot(gd, p.data, p.layout, {responsive: true, displaylogo: false});
      if (timings.firstPlot === undefined) timings.firstPlot = performance.now();
      gds[p.id] = gd;
      if (p.time) linked.push(gd);
    }
    let busy = false;  // zoom one time plot: every time plot follows
    for (const gd of linked) {
      gd.on('plotly_relayout', (ev) => {
        if (busy) return;
        let update = null;
        const x0 = ev['xaxis.range[0]'], x1 = ev['xaxis.range[1]'];
        if (x0 !== undefined) update = {'xaxis.range': [x0, x1]};
        else if (ev['xaxis.range']) update = {'xaxis.range': ev['xaxis.range']};
        else if (ev['xaxis.autorange']) update = {'xaxis.autorange': true};
        if (update === null) return;
        busy = true;
        Promise.all(linked.filter((o) => o !== gd).map((o) => Plotly.relayout(o, update)))
          .finally(() => { busy = false; });
      });
    }
    PAGE_SCRIPT
    timings.allPlots = performance.now();
    document.body.dataset.ready = 'true';
  } catch (err) {
    document.body.dataset.error = String(err);
    throw err;
  }
})();
"""


def _script_json(obj: object) -> str:
    """JSON inside a <script> element: "</" cannot end the element early."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")


def render(page: Page) -> str:
    """The page as one HTML document: styles, plotly.js and the data inside."""
    e = html.escape
    verdict_class = "none" if page.passed is None else ("pass" if page.passed else "fail")
    passed_attr = "" if page.passed is None else f' data-passed="{str(page.passed).lower()}"'
    divs = [f'<div id="{e(p.id)}" class="plot {p.size}"></div>' for p in page.plots]
    spec = {
        "plots": [
            {"id": p.id, "data": p.data, "layout": p.layout, "time": p.time} for p in page.plots
        ]
    }
    return "\n".join(
        [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{e(page.title)}</title>",
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<style>{_STYLE}</style></head><body>",
            f"<h1>{e(page.title)}</h1>",
            f'<p class="sub">{e(page.subtitle)}</p>',
            f'<div id="verdict" class="{verdict_class}"{passed_attr}>{e(page.verdict_text)}</div>',
            *page.before,
            *(["<h2>Plots</h2>", *divs] if divs else []),
            *page.after,
            '<script id="plotly-gz" type="application/octet-stream">',
            _plotly_js_gz_b64(),
            "</script>",
            f'<script id="report-data" type="application/json">{_script_json(spec)}</script>',
            "<script>" + _LOADER.replace("PAGE_SCRIPT", page.script) + "</script>",
            "</body></html>",
        ]
    )


# -- tables ----------------------------------------------------------------------------


def _cell(value: object) -> str:
    if value is None:
        return "<td>—</td>"
    if isinstance(value, bool):
        return f"<td>{'yes' if value else 'no'}</td>"
    if isinstance(value, int | float):
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        return f'<td class="num">{text}</td>'
    return f"<td>{html.escape(str(value))}</td>"


def table(
    headers: Sequence[str],
    rows: Sequence[Sequence[object]],
    id: str,
    row_ids: Sequence[str] | None = None,
    row_classes: Sequence[str] | None = None,
) -> str:
    """An HTML table; numbers to 6 significant digits, None as —."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = []
    for k, row in enumerate(rows):
        rid = f' id="{html.escape(row_ids[k])}"' if row_ids else ""
        cls = f' class="{row_classes[k]}"' if row_classes and row_classes[k] else ""
        body.append(f"<tr{rid}{cls}>{''.join(_cell(v) for v in row)}</tr>")
    return f'<table id="{id}"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def flatten(obj: object, prefix: str = "") -> list[tuple[str, object]]:
    """Nested dicts and lists as (dotted key, value) pairs; lists of numbers kept whole."""
    if isinstance(obj, dict):
        out: list[tuple[str, object]] = []
        for k, v in obj.items():
            out += flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(obj, list) and obj and not all(isinstance(v, int | float) for v in obj):
        out = []
        for i, v in enumerate(obj):
            out += flatten(v, f"{prefix}.{i}")
        return out
    if isinstance(obj, list):
        return [(prefix, ", ".join(f"{v:g}" for v in obj) if obj else "")]
    return [(prefix, obj)]


def requirements_section(checks: Sequence[Mapping]) -> str:
    """The requirements with pass or fail, the worst margin and when."""
    rows = [
        [
            c["name"],
            "pass" if c["passed"] else "FAIL",
            c.get("margin"),
            c.get("unit", ""),
            None if c.get("at_s") is None else 1e3 * c["at_s"],
            c.get("detail", ""),
        ]
        for c in checks
    ]
    classes = ["" if c["passed"] else "fail" for c in checks]
    headers = ("requirement", "result", "worst margin", "unit", "at (ms)", "what")
    return "<h2>Requirements</h2>" + table(headers, rows, "requirements", row_classes=classes)


def scenario_section(scenario: Mapping | None) -> str:
    """The scenario as run: its every parameter, folded."""
    if not scenario:
        return ""
    pairs = flatten(dict(scenario))
    return (
        f"<h2>Scenario as run</h2><details><summary>{len(pairs)} parameters "
        "(from manifest.json)</summary>"
        + table(("parameter", "value"), [list(p) for p in pairs], "scenario")
        + "</details>"
    )


def scenario_summary(
    scenario: Mapping | None, controller: bool = True, description: bool = True
) -> str:
    """The scenario in one line: model, controller, duration, speed, the load steps."""
    if not scenario:
        return "scenario not recorded"
    loads = scenario.get("load", {}).get("segments", [])
    steps = " → ".join(
        f"{seg[1].get('power', 0.0) / 1e3:.4g} kW at {1e3 * seg[0]:g} ms"
        if isinstance(seg[1], dict) and "power" in seg[1]
        else f"{seg[1].get('type', 'load')} at {1e3 * seg[0]:g} ms"
        for seg in loads
    )
    speeds = scenario.get("speed", {}).get("points", [])
    speed = ", ".join(f"{p[1]:g} rpm at {1e3 * p[0]:g} ms" for p in speeds)
    who = f", controller {scenario.get('controller')}" if controller else ""
    what = f"{scenario.get('description', '')}. " if description else ""
    return (
        f"{what}{scenario.get('model')} model{who}, "
        f"{1e3 * float(scenario.get('duration', 0.0)):g} ms; speed {speed}; loads {steps}"
    )


# -- decimation ------------------------------------------------------------------------


def keep_windows(times_s: Sequence[float]) -> list[tuple[float, float]]:
    """The windows kept at full resolution around ``times_s`` (load events, trips)."""
    return [(t - KEEP_BEFORE_S, t + KEEP_AFTER_S) for t in times_s]


def display_indices(
    t: np.ndarray,
    ys: Sequence[np.ndarray],
    windows: Sequence[tuple[float, float]] = (),
    buckets: int = BUCKETS,
) -> np.ndarray:
    """Indices of the samples to display, increasing: all of them when there are at most
    2 ``buckets``; else every sample inside ``windows`` (s, s) and, in each of
    ``buckets`` runs of equal sample count, the smallest and the largest of each of
    ``ys`` (NaN ignored; an all-NaN bucket keeps its first sample, a gap)."""
    n = len(t)
    if n <= 2 * buckets:
        return np.arange(n)
    size = -(-n // buckets)
    pad = size * buckets - n
    keep = [np.arange(0, n, size), np.array([n - 1])]  # each bucket's first sample, the last
    base = np.arange(buckets) * size
    for y in ys:
        y = np.asarray(y, dtype=float)
        grid = np.concatenate([y, np.full(pad, np.nan)]).reshape(buckets, size)
        nan = np.isnan(grid)
        lo = np.argmin(np.where(nan, np.inf, grid), axis=1)
        hi = np.argmax(np.where(nan, -np.inf, grid), axis=1)
        keep += [base + lo, base + hi]
    for a, b in windows:
        keep.append(np.flatnonzero((t >= a) & (t <= b)))
    idx = np.unique(np.concatenate(keep))
    return idx[idx < n]


def typed(values: np.ndarray, dtype: str = "f4") -> dict:
    """An array as plotly.js's base64 typed array (little-endian)."""
    arr = np.ascontiguousarray(np.asarray(values, dtype=np.dtype(dtype).newbyteorder("<")))
    return {"dtype": dtype, "bdata": base64.b64encode(arr.tobytes()).decode()}


def line(x_ms: np.ndarray, y: np.ndarray, name: str, color: str, **extra: object) -> dict:
    """A line trace: x the time in ms (float64), y float32."""
    style: dict[str, object] = {"color": color, "width": 1.5}
    for key in ("dash", "width"):
        if key in extra:
            style[key] = extra.pop(key)
    trace: dict[str, object] = {
        "type": "scatter",
        "mode": "lines",
        "name": name,
        "x": typed(x_ms, "f8"),
        "y": typed(y),
        "line": style,
    }
    return trace | extra


def level(x0: float, x1: float, y: float, name: str, color: str, **extra: object) -> dict:
    """A constant (a bound, a reference) as a two-point line over [x0, x1] ms."""
    return line(np.array([x0, x1]), np.array([y, y]), name, color, dash="dash", width=1.0, **extra)


def time_layout(title: str, y_title: str, **extra: object) -> dict:
    """A time plot's layout: the title on top at the left, the legend in a row under it
    (clear of the tool bar on the right), time in ms."""
    layout = {
        "title": {"text": title, "x": 0.01, "xanchor": "left", "y": 0.99, "yanchor": "top"},
        "xaxis": {"title": {"text": TIME_AXIS}},
        "yaxis": {"title": {"text": y_title}},
        "margin": {"l": 70, "r": 20, "t": 68, "b": 45},
        "legend": {"orientation": "h", "x": 0.0, "xanchor": "left", "y": 1.0, "yanchor": "bottom"},
        "hovermode": "x unified",
    }
    layout.update(extra)
    return layout


def event_shapes(times_s: Sequence[float], color: str = "#888", dash: str = "dot") -> list[dict]:
    """Vertical lines at ``times_s`` over the whole plot height."""
    return [
        {
            "type": "line",
            "xref": "x",
            "yref": "paper",
            "x0": 1e3 * t,
            "x1": 1e3 * t,
            "y0": 0,
            "y1": 1,
            "line": {"color": color, "width": 1, "dash": dash},
        }
        for t in times_s
    ]


# -- what a run's plots show -----------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One run's time series (``TIMESERIES_COLUMNS``: ``t_s``, ``v_dc_V``, ...) and the
    windows kept at full resolution (s, s). Each trace is decimated on its own
    (:meth:`points`): its own envelope, so that a trace carries at most ≈ 2 ``BUCKETS``
    points beside the windows."""

    name: str
    columns: Mapping[str, np.ndarray]
    windows: tuple[tuple[float, float], ...]

    def __getitem__(self, name: str) -> np.ndarray:
        return np.asarray(self.columns[name], dtype=float)

    def __len__(self) -> int:
        return len(self.columns["t_s"])

    def points(self, *ys: np.ndarray) -> np.ndarray:
        """The display indices of a trace of ``ys`` (the envelope of each)."""
        return display_indices(self["t_s"], ys, self.windows)

    def line(self, y: np.ndarray, name: str, color: str, **extra: object) -> dict:
        """A time trace of ``y``, decimated."""
        k = self.points(y)
        return line(1e3 * self["t_s"][k], y[k], name, color, **extra)


def make_run(name: str, columns: Mapping[str, np.ndarray], instants_s: Sequence[float]) -> Run:
    """The run with full resolution around ``instants_s`` (load events, trips)."""
    return Run(name, columns, tuple(keep_windows(instants_s)))


def _bounds(scenario: Mapping) -> tuple[float, float, float]:
    bus, req = scenario["bus"], scenario.get("requirements", {})
    low = req.get("v_dc_min_V") or bus["v_min"]
    high = req.get("v_dc_max_V") or bus["v_max"]
    return float(bus["v_ref"]), float(low), float(high)


def event_times(scenario: Mapping) -> list[float]:
    return [float(seg[0]) for seg in scenario.get("load", {}).get("segments", [])[1:]]


def envelope_traces(scenario: Mapping, x1: float) -> list[dict]:
    """The transient envelope after each load event (``docs/requirements.md``): v_ref
    plus (upper) or minus (lower) the polyline, linear between its points, its last value
    held until the next event (or ``x1`` ms)."""
    req = scenario.get("requirements", {})
    v_ref = float(scenario["bus"]["v_ref"])
    events = [1e3 * t for t in event_times(scenario)]
    traces: list[dict] = []
    for sign, key in ((1.0, "envelope_upper_V"), (-1.0, "envelope_lower_V")):
        poly = req.get(key) or []
        for t_e, t_next in itertools.pairwise([*events, x1]):  # none without an event
            if not poly:
                continue
            xs = [t_e + p[0] for p in poly if t_e + p[0] < t_next] + [t_next]
            ys = [v_ref + sign * float(np.interp(x - t_e, *np.array(poly).T)) for x in xs]
            traces.append(
                line(np.array(xs), np.array(ys), "transient envelope", "#7f7f7f",
                     dash="dashdot", width=1.0, legendgroup="envelope",
                     showlegend=not traces)
            )  # fmt: skip
    return traces


def bus_plot(runs: Sequence[Run], scenario: Mapping, trips_s: Sequence[float]) -> Plot:
    """v_dc of each run with v*, its ±1 % band, the bounds and the transient envelope."""
    v_ref, low, high = _bounds(scenario)
    x1 = 1e3 * float(scenario.get("duration", max(float(r.columns["t_s"][-1]) for r in runs)))
    band = {"legendgroup": "band", "hoverinfo": "skip"}
    data = [
        level(0.0, x1, 0.99 * v_ref, "±1 % of v*", "rgba(44,160,44,0.0)", showlegend=False, **band),
        level(
            0.0,
            x1,
            1.01 * v_ref,
            "±1 % of v*",
            "rgba(44,160,44,0.0)",
            fill="tonexty",
            fillcolor="rgba(44,160,44,0.15)",
            **band,
        ),  # fmt: skip
        level(0.0, x1, v_ref, "v*", "#2ca02c"),
        level(0.0, x1, low, "bounds", "#d62728", legendgroup="bounds"),
        level(0.0, x1, high, "bounds", "#d62728", legendgroup="bounds", showlegend=False),
    ]
    data += envelope_traces(scenario, x1)
    values = []
    for k, run in enumerate(runs):
        name = "v_dc" if len(runs) == 1 else run.name
        color = "#1f77b4" if len(runs) == 1 else COLORS[k % len(COLORS)]
        v = run["v_dc_V"]
        values.append(v)
        data.append(run.line(v, name, color, meta="bus"))
    finite = np.concatenate(
        [v[np.isfinite(v)] for v in values] + [np.array([0.99 * v_ref, 1.01 * v_ref])]
    )
    lo, hi = float(finite.min()), float(finite.max())
    pad = 0.08 * (hi - lo)
    shapes = event_shapes(event_times(scenario)) + event_shapes(trips_s, "#d62728", "dash")
    layout = time_layout(
        "Bus voltage (dotted: load events; red dashed: trips)",
        "v_dc (V)",
        shapes=shapes,
    )
    layout["yaxis"]["range"] = [lo - pad, hi + pad]
    return Plot("plot-bus", data, layout)


def currents_plot(runs: Sequence[Run], scenario: Mapping, trips_s: Sequence[float]) -> Plot:
    """i_d and i_q with their references; with several runs, i_d and i_q on two panels."""
    shapes = event_shapes(event_times(scenario)) + event_shapes(trips_s, "#d62728", "dash")
    if len(runs) == 1:
        run = runs[0]
        data = [
            run.line(run["i_d_A"], "i_d", "#1f77b4"),
            run.line(run["i_d_ref_A"], "i_d*", "#1f77b4", dash="dash", width=1.0),
            run.line(run["i_q_A"], "i_q", "#ff7f0e"),
            run.line(run["i_q_ref_A"], "i_q*", "#ff7f0e", dash="dash", width=1.0),
        ]
        return Plot(
            "plot-currents",
            data,
            time_layout("dq currents (dashed: references)", "current (A)", shapes=shapes),
        )
    data = []
    for k, run in enumerate(runs):
        c = COLORS[k % len(COLORS)]
        g = {"legendgroup": run.name}
        data += [
            run.line(run["i_d_A"], run.name, c, **g),
            run.line(run["i_d_ref_A"], f"{run.name} i_d*", c, dash="dash", width=1.0,
                 showlegend=False, **g),
            run.line(run["i_q_A"], run.name, c, xaxis="x", yaxis="y2", showlegend=False, **g),
            run.line(run["i_q_ref_A"], f"{run.name} i_q*", c, dash="dash", width=1.0,
                 xaxis="x", yaxis="y2", showlegend=False, **g),
        ]  # fmt: skip
    layout = time_layout("dq currents (solid) and references (dashed)", "i_d (A)", shapes=shapes)
    layout["yaxis"]["domain"] = [0.54, 1.0]
    layout["yaxis2"] = {"title": {"text": "i_q (A)"}, "domain": [0.0, 0.46]}
    layout["xaxis"]["anchor"] = "y2"  # the time axis under the lower panel
    return Plot("plot-currents", data, layout, size="tall")


def circle_plot(runs: Sequence[Run], scenario: Mapping) -> Plot:
    """The measured dq currents in the plane with the current circle |i| = I_peak."""
    i_peak = float(scenario["machine"]["i_peak"])
    angle = np.linspace(0.0, 2.0 * np.pi, 361)
    data = [
        {
            "type": "scatter",
            "mode": "lines",
            "name": "I_peak",
            "x": typed(i_peak * np.cos(angle)),
            "y": typed(i_peak * np.sin(angle)),
            "line": {"color": "#444", "width": 1, "dash": "dash"},
            "hoverinfo": "skip",
        }
    ]
    for k, run in enumerate(runs):
        k_dq = run.points(run["i_d_A"], run["i_q_A"])
        data.append(
            {
                "type": "scatter",
                "mode": "lines",
                "name": "i_dq" if len(runs) == 1 else run.name,
                "x": typed(run["i_d_A"][k_dq]),
                "y": typed(run["i_q_A"][k_dq]),
                "line": {"color": COLORS[k % len(COLORS)], "width": 1.2},
            }
        )
    reach = 1.1 * i_peak
    layout = {
        "title": {"text": "dq currents in the plane, current circle", "x": 0.01, "xanchor": "left"},
        "xaxis": {
            "title": {"text": "i_d (A)"},
            "range": [-reach, 0.3 * i_peak],
            "scaleanchor": "y",
        },
        "yaxis": {"title": {"text": "i_q (A)"}, "range": [-reach, 0.3 * i_peak]},
        "margin": {"l": 70, "r": 20, "t": 40, "b": 45},
        "legend": {"x": 0.02, "y": 0.98},
    }
    return Plot("plot-circle", data, layout, time=False, size="square")


def duty_plot(runs: Sequence[Run], scenario: Mapping) -> Plot:
    """The modulation index |d_dq| (1: the linear limit); one run also d_d and d_q."""
    x1 = 1e3 * float(scenario.get("duration", 0.0)) or 1e3 * float(runs[0]["t_s"][-1])
    data = [level(0.0, x1, 1.0, "|d| = 1", "#d62728")]
    for k, run in enumerate(runs):
        d_abs = np.hypot(run["d_d"], run["d_q"])
        if len(runs) == 1:
            data += [
                run.line(run["d_d"], "d_d", "#1f77b4"),
                run.line(run["d_q"], "d_q", "#ff7f0e"),
                run.line(d_abs, "|d_dq|", "#444"),
            ]
        else:
            data.append(run.line(d_abs, run.name, COLORS[k % len(COLORS)]))
    title = "Duties (modulation index)" if len(runs) == 1 else "Modulation index |d_dq|"
    return Plot(
        "plot-duties",
        data,
        time_layout(title, "duty (-)", shapes=event_shapes(event_times(scenario))),
    )


def power_plot(runs: Sequence[Run], scenario: Mapping) -> Plot:
    """Air-gap power (kW) and torque (N·m) on two panels (generating: negative)."""
    data = []
    for k, run in enumerate(runs):
        c = COLORS[k % len(COLORS)]
        name = run.name if len(runs) > 1 else None
        g = {"legendgroup": run.name}
        data += [
            run.line(1e-3 * run["p_e_W"], name or "P_e", c, **g),
            run.line(run["torque_Nm"], name or "T_e", "#ff7f0e" if name is None else c,
                 yaxis="y2", showlegend=name is None, **g),
        ]  # fmt: skip
    layout = time_layout(
        "Air-gap power and torque (motor convention: negative when generating)",
        "P_e (kW)",
        shapes=event_shapes(event_times(scenario)),
    )
    layout["yaxis"]["domain"] = [0.54, 1.0]
    layout["yaxis2"] = {"title": {"text": "T_e (N·m)"}, "domain": [0.0, 0.46]}
    layout["xaxis"]["anchor"] = "y2"  # the time axis under the lower panel
    return Plot("plot-power", data, layout, size="tall")


def speed_plot(runs: Sequence[Run], scenario: Mapping) -> Plot | None:
    """The speed, when it varies."""
    if not any(np.ptp(r["speed_rpm"]) > 0 for r in runs):
        return None
    data = [
        r.line(r["speed_rpm"], "speed" if len(runs) == 1 else r.name, COLORS[k % len(COLORS)])
        for k, r in enumerate(runs)
    ]
    return Plot("plot-speed", data, time_layout("Speed", "speed (rpm)"))


UNIT_GROUPS = (  # a column's name ends in its unit: one plot per unit
    ("_V", "Voltages", "voltage (V)", 1.0),
    ("_A", "Currents", "current (A)", 1.0),
    ("_W", "Powers", "power (kW)", 1e-3),
    ("rpm", "Speeds", "speed (rpm)", 1.0),
)


def column_plots(run: Run) -> list[Plot]:
    """A time series without a scenario to interpret it: every column against time, one
    linked plot per unit (the columns' names end in it), the rest on a plot of their own."""
    groups: dict[str, list[str]] = {}
    for name in run.columns:
        if name == "t_s":
            continue
        suffix = next((g[0] for g in UNIT_GROUPS if name.endswith(g[0])), "")
        groups.setdefault(suffix, []).append(name)
    plots = []
    for suffix, title, axis, scale in (*UNIT_GROUPS, ("", "Other columns", "value (-)", 1.0)):
        names = groups.get(suffix, [])
        if names:
            data = [
                run.line(scale * run[n], n, COLORS[k % len(COLORS)]) for k, n in enumerate(names)
            ]
            pid = f"plot-columns-{suffix.strip('_') or 'other'}"
            plots.append(Plot(pid, data, time_layout(title, axis)))
    return plots


def phase_plot(run: Run, scenario: Mapping) -> Plot:
    """The phase currents of one run, on its sample grid (the paper's Fig. 4b)."""
    data = [
        run.line(run[f"i_{p}_A"], f"i_{p}", color)
        for p, color in zip("abc", ("#1f77b4", "#ff7f0e", "#9467bd"), strict=True)
    ]
    layout = time_layout(
        "Phase currents", "current (A)", shapes=event_shapes(event_times(scenario))
    )
    return Plot("plot-phase", data, layout)


def pwm_plot(waveform: Run) -> Plot:
    """The phase currents at every switching interval of the waveform window."""
    data = [
        waveform.line(waveform[f"i_{p}_A"], f"i_{p} (PWM)", color)
        for p, color in zip("abc", ("#1f77b4", "#ff7f0e", "#9467bd"), strict=True)
    ]
    t = 1e3 * waveform["t_s"]
    title = f"PWM phase currents, every switching interval, {t[0]:.4g}–{t[-1]:.4g} ms"
    return Plot("plot-pwm", data, time_layout(title, "current (A)"))


def time_plots(runs: Sequence[Run], scenario: Mapping, trips_s: Sequence[float]) -> list[Plot]:
    runs = [r for r in runs if len(r)]
    if not runs:
        return []
    plots = [
        bus_plot(runs, scenario, trips_s),
        currents_plot(runs, scenario, trips_s),
        duty_plot(runs, scenario),
        power_plot(runs, scenario),
        speed_plot(runs, scenario),
        circle_plot(runs, scenario),
    ]
    return [p for p in plots if p is not None]


# -- simulate ---------------------------------------------------------------------------


def simulate_page(
    run: Mapping,
    metrics: Mapping,
    columns: Mapping[str, np.ndarray] | None,
    waveform: Mapping[str, np.ndarray] | None = None,
) -> Page:
    """The report of a run: ``run`` as in the manifest, ``metrics.json``, the time series
    (``TIMESERIES_COLUMNS``; None: not available) and, of a switching run that wrote it,
    ``waveform.csv``'s columns."""
    scenario = run.get("scenario") or {}
    verdict = metrics.get("verdict")
    trips_s = [float(tr["t_s"]) for tr in metrics.get("trips", [])]
    plots: list[Plot] = []
    if columns is not None and len(columns["t_s"]) and scenario:
        one = make_run("run", columns, event_times(scenario) + trips_s)
        plots = time_plots([one], scenario, trips_s)
        plots.insert(4, phase_plot(one, scenario))
    elif columns is not None and len(columns["t_s"]):  # a run of another kind (a grid)
        plots = column_plots(Run("run", columns, ()))
    if waveform is not None and len(waveform["t_s"]):
        plots.append(pwm_plot(Run("waveform", waveform, ())))
    summary = (
        scenario_summary(scenario, description=False)
        if scenario
        else ", ".join(f"{k} {v}" for k, v in run.items() if isinstance(v, str)) or "not recorded"
    )
    before = [f'<p id="scenario-summary">{html.escape(summary)}</p>']
    if verdict:
        before.append(requirements_section(verdict["checks"]))
    shown = {k: v for k, v in metrics.items() if k != "verdict"}
    after = [
        "<h2>Metrics</h2>"
        + table(("metric", "value"), [list(p) for p in flatten(shown)], "metrics"),
        scenario_section(scenario),
    ]
    passed = None if not verdict else bool(verdict["passed"])
    text = {None: "no verdict recorded", True: "verdict: every requirement met",
            False: "verdict: requirements failed"}[passed]  # fmt: skip
    if verdict and not passed:
        text += ": " + ", ".join(c["name"] for c in verdict["checks"] if not c["passed"])
    name = metrics.get("scenario") or scenario.get("name") or run.get("grid") or "run"
    what = [
        "pmsg-nmpc simulate",
        *([f"{metrics['model']} model"] if metrics.get("model") else []),
        *([f"controller {metrics['controller']}"] if metrics.get("controller") else []),
        *([f"{metrics['simulated_s'] * 1e3:g} ms simulated"] if metrics.get("simulated_s") else []),
    ]
    return Page(
        title=f"{name}: {scenario['description']}" if scenario.get("description") else name,
        subtitle=" · ".join(what),
        passed=passed,
        verdict_text=text,
        before=before,
        plots=plots,
        after=after,
    )


# -- compare ----------------------------------------------------------------------------


def compare_page(
    run: Mapping, comparison: Mapping, series: Mapping[str, Mapping[str, np.ndarray]]
) -> Page:
    """The report of a comparison: ``run`` as in the manifest, ``comparison.json``, and
    the time series of each controller that has them (``series[name]``), overlaid."""
    scenario = run.get("scenario") or {}
    # a row per controller (a grid's comparison: per variant)
    rows = [
        {**r, "controller": r.get("controller") if "variant" not in r else r["variant"]}
        for r in comparison.get("controllers") or comparison.get("runs") or []
    ]
    verdict_rows = [
        [
            r["controller"],
            "pass" if r.get("passed") else "FAIL",
            "; ".join(r.get("failed", [])) or "",
        ]
        for r in rows
    ]
    classes = ["" if r.get("passed") else "fail" for r in rows]
    skip = ("controller", "variant", "failed", "passed")
    flat = [dict(flatten({k: v for k, v in r.items() if k not in skip})) for r in rows]
    keys = list(dict.fromkeys(k for f in flat for k in f))  # every row's, in order
    metric_rows = [[k, *(f.get(k) for f in flat)] for k in keys]
    passed = bool(rows) and all(r.get("passed") for r in rows)
    failing = ", ".join(str(r["controller"]) for r in rows if not r.get("passed"))
    text = (
        "no runs recorded"
        if not rows
        else "verdict: every controller met every requirement"
        if passed
        else f"verdict: requirements failed for {failing}"
    )
    runs = []
    trips_s: list[float] = []
    events = event_times(scenario)
    for r in rows:
        cols = series.get(r["controller"])
        if cols is not None and len(cols["t_s"]):
            trip_t = [float(tr.split("@")[1].removesuffix("s")) for tr in r.get("trips", [])]
            trips_s += trip_t
            runs.append(make_run(r["controller"], cols, events + trip_t))
    return Page(
        title=f"{comparison.get('scenario') or comparison.get('grid')}: controllers compared",
        subtitle=" · ".join(
            ["pmsg-nmpc compare"]
            + ([f"{comparison['model']} model"] if comparison.get("model") else [])
            + ([scenario_summary(scenario, controller=False)] if scenario else [])
        ),
        passed=passed if rows else None,
        verdict_text=text,
        before=[
            "<h2>Requirements per controller</h2>"
            + table(
                ("controller", "result", "failed requirements"),
                verdict_rows,
                "requirements",
                row_classes=classes,
            )
        ],
        plots=time_plots(runs, scenario, trips_s) if scenario else [],
        after=[
            "<h2>Metrics</h2>"
            + table(("metric", *(r["controller"] for r in rows)), metric_rows, "metrics"),
            scenario_section(scenario),
        ],
    )


# -- folders ----------------------------------------------------------------------------


def read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ParameterError(f"{path}: missing; the folder is not whole") from None
    except (OSError, ValueError) as exc:
        raise ParameterError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: not a JSON object")
    return data


def read_timeseries(path: Path) -> dict[str, np.ndarray] | None:
    """A timeseries CSV (header line, then numbers) as columns; None when absent."""
    if not path.is_file():
        return None
    with path.open() as fh, warnings.catch_warnings():
        # a run that recorded no sample has the header alone: numpy warns, "no data"
        warnings.simplefilter("ignore", UserWarning)
        names = fh.readline().strip().split(",")
        table_ = np.loadtxt(fh, delimiter=",", ndmin=2)
    if table_.size == 0:
        table_ = np.zeros((0, len(names)))
    return {name: table_[:, k] for k, name in enumerate(names)}


def comparison_series_name(controller: str) -> str:
    """The file of a compared controller's time series."""
    return f"timeseries_{controller}.csv"


def simulate_from_folder(folder: Path, manifest: dict) -> Page:
    return simulate_page(
        manifest.get("run") or {},
        read_json(folder / "metrics.json"),
        read_timeseries(folder / "timeseries.csv"),
        read_timeseries(folder / "waveform.csv"),
    )


def compare_from_folder(folder: Path, manifest: dict) -> Page:
    comparison = read_json(folder / "comparison.json")
    series = {}
    for row in comparison.get("controllers", []):
        cols = read_timeseries(folder / comparison_series_name(row["controller"]))
        if cols is not None:
            series[row["controller"]] = cols
    return compare_page(manifest.get("run") or {}, comparison, series)


def _bode(
    pid: str, title: str, table_: Mapping[str, np.ndarray], pairs: Sequence[tuple[str, str]]
) -> Plot:
    """Magnitude (dB) over phase (°) against log frequency, one trace per level and
    quantity (``pairs``: column prefix, legend name)."""
    data: list[dict] = []
    levels = np.unique(table_["level"]).astype(int)
    for k, level_ in enumerate(levels):
        sel = table_["level"] == level_
        f = table_["frequency_Hz"][sel]
        for j, (prefix, name) in enumerate(pairs):
            color = COLORS[(k * len(pairs) + j) % len(COLORS)]
            g = {"legendgroup": f"{level_}{prefix}", "mode": "lines"}
            label = f"{name}, level {level_}"
            data += [
                {"type": "scatter", "name": label, "x": typed(f, "f8"),
                 "y": typed(table_[f"{prefix}_mag_dB"][sel]), "line": {"color": color}, **g},
                {"type": "scatter", "name": label, "x": typed(f, "f8"), "showlegend": False,
                 "y": typed(table_[f"{prefix}_phase_deg"][sel]), "line": {"color": color},
                 "yaxis": "y2", **g},
            ]  # fmt: skip
    layout = {
        "title": {"text": title, "x": 0.01, "xanchor": "left", "y": 0.99, "yanchor": "top"},
        "xaxis": {"title": {"text": "frequency (Hz)"}, "type": "log", "anchor": "y2"},
        "yaxis": {"title": {"text": "magnitude (dB)"}, "domain": [0.52, 1.0]},
        "yaxis2": {"title": {"text": "phase (°)"}, "domain": [0.0, 0.46]},
        "margin": {"l": 70, "r": 20, "t": 68, "b": 45},
        "legend": {"orientation": "h", "x": 0.0, "xanchor": "left", "y": 1.0, "yanchor": "bottom"},
        "hovermode": "x unified",
    }
    return Plot(pid, data, layout, time=False, size="tall")


def _poles(modes: Mapping[str, np.ndarray]) -> Plot:
    """The closed loop's eigenvalues in the z-plane, per level, with the unit circle."""
    angle = np.linspace(0.0, 2.0 * np.pi, 361)
    data: list[dict] = [
        {"type": "scatter", "mode": "lines", "name": "|z| = 1", "x": typed(np.cos(angle)),
         "y": typed(np.sin(angle)), "line": {"color": "#444", "dash": "dash", "width": 1},
         "hoverinfo": "skip"}
    ]  # fmt: skip
    for k, level_ in enumerate(np.unique(modes["level"]).astype(int)):
        sel = modes["level"] == level_
        data.append(
            {"type": "scatter", "mode": "markers", "name": f"level {level_}",
             "x": typed(modes["z_real"][sel]), "y": typed(modes["z_imag"][sel]),
             "marker": {"color": COLORS[k % len(COLORS)], "symbol": "x", "size": 9}}
        )  # fmt: skip
    layout = {
        "title": {"text": "Closed-loop eigenvalues (z-plane)", "x": 0.01, "xanchor": "left"},
        "xaxis": {"title": {"text": "Re z (-)"}, "range": [-1.1, 1.1], "scaleanchor": "y"},
        "yaxis": {"title": {"text": "Im z (-)"}, "range": [-1.1, 1.1]},
        "margin": {"l": 70, "r": 20, "t": 40, "b": 45},
    }
    return Plot("plot-poles", data, layout, time=False, size="square")


def stability_from_folder(folder: Path, manifest: dict) -> Page:
    """The report of a ``pmsg-nmpc stability`` folder, from its files: per load level
    whether it is stable, its margins and boundary; Z_out against the load's Z_in, the
    loop gain, the eigenvalues."""
    summary = read_json(folder / "stability.json")
    levels = summary.get("levels", [])
    headers = ("level", "controller", "at (ms)", "speed (rpm)", "load (kW)", "stable",
               "largest |z|", "loop GM (dB)", "loop PM (°)", "crossover (Hz)",
               "Middlebrook GM (dB)", "|Z_in|/|Z_out| (dB)", "boundary (kW)",
               "limited by")  # fmt: skip
    rows = []
    for k, lv in enumerate(levels):
        loop, mb = lv.get("loop_gain_margins") or {}, lv.get("middlebrook_margins") or {}
        boundary = lv.get("boundary") or {}
        power = (lv.get("load") or {}).get("power_W")
        largest = boundary.get("largest_power_W")
        rows.append([
            k, lv.get("controller"), 1e3 * lv.get("t_s", 0.0), lv.get("speed_rpm"),
            None if power is None else power / 1e3, bool(lv.get("stable")),
            lv.get("largest_eigenvalue_magnitude"), loop.get("gain_margin_dB"),
            loop.get("phase_margin_deg"), loop.get("crossover_Hz"), mb.get("gain_margin_dB"),
            lv.get("impedance_ratio_margin_dB"), None if largest is None else largest / 1e3,
            boundary.get("limited_by"),
        ])  # fmt: skip
    passed = bool(levels) and all(lv.get("stable") for lv in levels)
    unstable = [str(k) for k, lv in enumerate(levels) if not lv.get("stable")]
    text = (
        "verdict: every load level is stable"
        if passed
        else "verdict: unstable at level " + ", ".join(unstable)
        if unstable
        else "no load level analysed"
    )
    plots = []
    impedance = read_timeseries(folder / "impedance.csv")
    if impedance is not None and len(impedance["level"]):
        plots.append(_bode("plot-zout", "Output impedance Z_out and the load's Z_in",
                           impedance, (("z_out", "Z_out"), ("z_in", "Z_in"))))  # fmt: skip
    loop_gain = read_timeseries(folder / "loop_gain.csv")
    if loop_gain is not None and len(loop_gain["level"]):
        plots.append(_bode("plot-loop", "Loop gain", loop_gain, (("loop_gain", "loop gain"),)))
    modes = read_timeseries(folder / "modes.csv")
    if modes is not None and len(modes["level"]):
        plots.append(_poles(modes))
    scenario = (manifest.get("run") or {}).get("scenario") or {}
    return Page(
        title=f"{summary.get('scenario')}: stability",
        subtitle=f"pmsg-nmpc stability · {summary.get('model')} model · "
        + (scenario_summary(scenario) if isinstance(scenario, dict) and scenario else ""),
        passed=passed if levels else None,
        verdict_text=text,
        before=["<h2>Load levels</h2>" + table(headers, rows, "levels")],
        plots=plots,
        after=[
            "<h2>Every figure of stability.json</h2><details><summary>"
            f"{len(flatten(summary))} values</summary>"
            + table(("quantity", "value"), [list(p) for p in flatten(summary)], "summary")
            + "</details>",
            scenario_section(scenario if isinstance(scenario, dict) else None),
        ],
    )


PageBuilder = Callable[[Path, dict], Page]
PAGE_BUILDERS: dict[str, PageBuilder] = {
    "simulate": simulate_from_folder,
    "compare": compare_from_folder,
    "stability": stability_from_folder,
}
SWEEP_KIND = "sweep"


def folder_kind(folder: Path) -> tuple[str, dict]:
    """The kind of a result folder and its manifest ({} for a sweep folder)."""
    if not folder.is_dir():
        raise ParameterError(f"{folder}: not a folder")
    if (folder / "manifest.json").is_file():
        manifest = read_json(folder / "manifest.json")
        if manifest.get("format") != "pmsg-nmpc result folder":
            raise ParameterError(f"{folder / 'manifest.json'}: not a pmsg-nmpc manifest")
        return str(manifest.get("kind")), manifest
    if (folder / "sweep.json").is_file():
        return SWEEP_KIND, {}
    raise ParameterError(
        f"{folder}: not a pmsg-nmpc result folder (no manifest.json or sweep.json)"
    )


def write_text_atomically(path: Path, text: str) -> None:
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        tmp.write_text(text, encoding="utf-8")
        with tmp.open("rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _list_in_manifest(folder: Path, path: Path) -> None:
    """Record ``path`` (name, size, SHA-256) in the folder's manifest, replacing an entry
    of the same name, so that the folder stays whole and replaceable."""
    manifest = read_json(folder / "manifest.json")
    data = path.read_bytes()
    entry = {"name": path.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    manifest["files"] = [f for f in manifest["files"] if f.get("name") != path.name] + [entry]
    write_text_atomically(folder / "manifest.json", json.dumps(manifest, indent=2) + "\n")


def write_report(folder: Path, builders: Mapping[str, PageBuilder] | None = None) -> Path:
    """Write ``folder/report.html`` from the folder's files; its path.

    ``builders`` maps a folder kind to its page builder (default :data:`PAGE_BUILDERS`);
    in a result folder the report is listed in the manifest."""
    folder = Path(folder)
    kind, manifest = folder_kind(folder)
    builders = PAGE_BUILDERS if builders is None else builders
    if kind not in builders:
        known = ", ".join(sorted(builders))
        raise ParameterError(f"{folder}: a {kind!r} folder has no report (reports: {known})")
    page = builders[kind](folder, manifest)
    path = folder / REPORT
    write_text_atomically(path, render(page))
    if manifest:
        _list_in_manifest(folder, path)
    return path


def report_writer(build: Callable[[], Page]) -> Callable[[Path], None]:
    """A writer of report.html for ``write_atomically``'s dictionary of files."""

    def write(path: Path) -> None:
        path.write_text(render(build()), encoding="utf-8")

    return write


# -- the writers of the commands' folders ---------------------------------------------


def simulate_report_writer(
    result: SimResult,
    scenario: Scenario,
    metrics: dict,
    run: dict,
    columns: Mapping[str, np.ndarray] | None = None,
) -> Callable[[Path], None]:
    """report.html of ``simulate``'s folder, from the run in memory (the same page as
    :func:`write_report` builds from the folder's files); ``columns`` are the run's
    ``timeseries_columns`` where the caller has them already."""

    def build() -> Page:
        series = timeseries_columns(result, scenario.plant_machine) if columns is None else columns
        waveform = None
        window = run.get("waveform_window_s")
        if window is not None and result.switching is not None:  # as waveform.csv holds it
            wf = result.switching.waveform
            keep = (wf.t >= window[0]) & (wf.t <= window[1])
            waveform = {name: values[keep] for name, values in wf.columns().items()}
        return simulate_page(plain_json(run), plain_json(metrics), series, waveform)  # type: ignore[arg-type]

    return report_writer(build)


def comparison_files(
    comparison: dict,
    results: Mapping[str, SimResult | None],
    scenario: Scenario | None,
    report: bool = True,
) -> dict[str, Callable[[Path], None]]:
    """The files a comparison folder adds to its tables and figures: each controller's
    time series (``timeseries_<controller>.csv``, with ``scenario``: the plant's machine
    gives P_e and the torque) and, unless ``report`` is false, report.html."""
    series: dict[str, dict[str, np.ndarray]] = {}
    if scenario is not None:
        for name, result in results.items():
            if result is not None and len(result["t"]):
                series[name] = timeseries_columns(result, scenario.plant_machine)
    writers: dict[str, Callable[[Path], None]] = {
        comparison_series_name(name): functools.partial(write_csv, columns=cols)
        for name, cols in series.items()
    }
    if report:
        run = {"scenario": plain_json(scenario) if scenario is not None else {}}
        writers[REPORT] = report_writer(
            lambda: compare_page(run, plain_json(comparison), series)  # type: ignore[arg-type]
        )
    return writers
