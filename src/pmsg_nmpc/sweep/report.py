"""The summary of a sweep folder: a table (runs per status, worst dip, slowest settling)
and figures, from the rows alone (nothing is rerun).

``[report] kind`` of the sweep file chooses the figures:

- ``map``: one panel per group (the string-valued grid axes, e.g. the controller) over two
  axes ``x`` and ``y`` (columns, default ``param.speed.speed_rpm`` and
  ``param.load.1.bus_power_kw``) for each metric of :data:`MAP_METRICS`, runs that lost
  regulation or tripped marked, and the ``edge`` column (default ``capability_kw.1``)
  drawn as the capability edge;
- ``distribution``: histograms per group of :data:`DISTRIBUTION_METRICS` and the fraction
  of runs that hold the bus;
- ``table``: the table only.

Only the rows of the keys in ``sweep.json`` (the last invocation's points) are used.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pmsg_nmpc.sweep.store import read_rows, read_sweep_json

STATUSES = ("ok", "regulation lost", "tripped", "infeasible", "error")
MAP_METRICS = (
    ("dip_V", "v_dc dip below v_ref (V)"),
    ("settling_ms", "±1 % settling after the step (ms)"),
    ("i_abs_max_A", "max |i_dq| (A)"),
    ("copper_loss_J", "copper loss over the run (J)"),
)
DISTRIBUTION_METRICS = (
    ("dip_V", "v_dc dip below v_ref (V)"),
    ("settling_ms", "slowest ±1 % settling (ms)"),
    ("levels.1.i_abs_ss_A", "steady-state |i| after the step (A)"),
)


def current_rows(out: Path) -> tuple[dict, list[dict]]:
    """(sweep.json, the rows of its keys)."""
    record = read_sweep_json(out)
    keys = set(record.get("keys", []))
    rows = [r for r in read_rows(out) if r["key"] in keys]
    return record, rows


def group_axes(record: dict) -> list[str]:
    """The grid axes with string values (base, controller, ...), as row columns."""
    spec = record["spec"]
    axes = ["param.base"] if len(spec.get("bases", [])) > 1 else []
    for path, values in spec.get("grid", {}).items():
        if values and all(isinstance(v, str) for v in values):
            axes.append(f"param.{path}")
    return axes


def group_of(row: dict, axes: list[str]) -> str:
    return " / ".join(str(row.get(a)) for a in axes) or "all"


def _num(x: Any) -> float:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


def summary(record: dict, rows: list[dict]) -> list[dict]:
    """One dict per group: runs, counts per status, worst dip, slowest settling."""
    axes = group_axes(record)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(group_of(r, axes), []).append(r)
    out = []
    for name, members in sorted(groups.items()):
        dips = [
            (_num(r.get("dip_V")), r)
            for r in members
            if _num(r.get("dip_V")) == _num(r.get("dip_V"))
        ]
        settle = [
            (_num(r.get("settling_ms")), r) for r in members if r.get("settling_ms") is not None
        ]
        worst_dip = max(dips, key=lambda d: d[0], default=(math.nan, None))
        slowest = max(settle, key=lambda d: d[0], default=(math.nan, None))
        out.append(
            {
                "group": name,
                "runs": len(members),
                **{s: sum(r["status"] == s for r in members) for s in STATUSES},
                "not settled": sum(not r.get("settled") for r in members if r["status"] == "ok"),
                "worst dip (V)": worst_dip[0],
                "worst dip point": None if worst_dip[1] is None else worst_dip[1]["point"],
                "slowest settling (ms)": slowest[0],
                "slowest point": None if slowest[1] is None else slowest[1]["point"],
            }
        )
    return out


def summary_table(record: dict, rows: list[dict]) -> Any:
    """The summary as a rich Table."""
    from rich.table import Table

    spec = record["spec"]
    table = Table(title=f"sweep {spec['name']}: {len(rows)} of {record['runs']} runs")
    lines = summary(record, rows)
    for col in (
        "group",
        "runs",
        *STATUSES,
        "not settled",
        "worst dip (V)",
        "slowest settling (ms)",
    ):
        table.add_column(col, justify="left" if col == "group" else "right")
    for s in lines:

        def f(x: float, point: Any) -> str:
            return "—" if x != x else f"{x:.2f} (#{point})"

        table.add_row(
            s["group"],
            str(s["runs"]),
            *(str(s[k]) for k in STATUSES),
            str(s["not settled"]),
            f(s["worst dip (V)"], s["worst dip point"]),
            f(s["slowest settling (ms)"], s["slowest point"]),
        )
    return table


def write_figures(out: Path, record: dict, rows: list[dict]) -> list[Path]:
    """The figures of ``[report] kind`` into ``out`` (PNG files, each written atomically)."""
    report = record["spec"].get("report", {})
    kind = report.get("kind", "distribution" if record["spec"].get("random") else "table")
    if not rows or kind == "table":
        return []
    import matplotlib

    matplotlib.use("Agg")
    if kind == "map":
        return _maps(out, record, rows, report)
    return _distributions(out, record, rows, report)


def _save(fig: Any, path: Path) -> Path:
    import os
    import secrets

    import matplotlib.pyplot as plt

    tmp = path.parent / f".{path.stem}.tmp-{secrets.token_hex(4)}.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _groups(record: dict, rows: list[dict]) -> dict[str, list[dict]]:
    axes = group_axes(record)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(group_of(r, axes), []).append(r)
    return dict(sorted(groups.items()))


def _maps(out: Path, record: dict, rows: list[dict], report: dict) -> list[Path]:
    import matplotlib.pyplot as plt
    import numpy as np

    x_col = report.get("x", "param.speed.speed_rpm")
    y_col = report.get("y", "param.load.1.bus_power_kw")
    edge_col = report.get("edge", "capability_kw.1")
    groups = _groups(record, rows)
    paths = []
    metrics = [*MAP_METRICS, ("status", "outcome")]
    colors = {"ok": "tab:green", "regulation lost": "tab:red", "tripped": "tab:orange",
              "infeasible": "tab:gray", "error": "black"}  # fmt: skip
    for metric, label in metrics:
        fig, axs = plt.subplots(
            1, len(groups), figsize=(4.6 * len(groups), 4.0), sharey=True, squeeze=False
        )
        values = [_num(r.get(metric)) for r in rows] if metric != "status" else []
        finite = [v for v in values if v == v]
        lo, hi = (min(finite), max(finite)) if finite else (0.0, 1.0)
        for ax, (name, members) in zip(axs[0], groups.items(), strict=True):
            xs = np.array([_num(r.get(x_col)) for r in members])
            ys = np.array([_num(r.get(y_col)) for r in members])
            if metric == "status":
                for status, color in colors.items():
                    sel = np.array([r["status"] == status for r in members])
                    if sel.any():
                        ax.scatter(xs[sel], ys[sel], c=color, s=28, label=status, marker="s")
                ax.legend(fontsize=7, loc="upper left")
            else:
                vs = np.array([_num(r.get(metric)) for r in members])
                ok = vs == vs
                sc = ax.scatter(xs[ok], ys[ok], c=vs[ok], s=30, marker="s", vmin=lo, vmax=hi,
                                cmap="viridis")  # fmt: skip
                bad = np.array([r["status"] != "ok" for r in members])
                ax.scatter(xs[bad], ys[bad], facecolors="none", edgecolors="red", s=60,
                           marker="o", label="lost / tripped / infeasible")  # fmt: skip
                if bad.any():
                    ax.legend(fontsize=7, loc="upper left")
            edge = sorted(
                {(_num(r.get(x_col)), _num(r.get(edge_col))) for r in members}, key=lambda p: p[0]
            )
            edge = [(a, b) for a, b in edge if a == a and b == b]
            if edge:
                ex, ey = zip(*edge, strict=True)
                ax.plot(ex, ey, "k--", lw=1.2, label="capability edge")
            ax.set_title(name, fontsize=10)
            ax.set_xlabel(x_col.removeprefix("param."))
            ax.grid(alpha=0.3)
        axs[0][0].set_ylabel(y_col.removeprefix("param."))
        if metric != "status" and finite:
            fig.colorbar(sc, ax=axs[0].tolist(), label=label, shrink=0.9)
        fig.suptitle(f"{record['spec']['name']}: {label}", fontsize=11)
        paths.append(_save(fig, out / f"map_{metric.replace('.', '_')}.png"))
    return paths


def _distributions(out: Path, record: dict, rows: list[dict], report: dict) -> list[Path]:
    import matplotlib.pyplot as plt
    import numpy as np

    groups = _groups(record, rows)
    metrics = [tuple(m) for m in report.get("metrics", [])] or list(DISTRIBUTION_METRICS)
    fig, axs = plt.subplots(1, len(metrics) + 1, figsize=(4.4 * (len(metrics) + 1), 3.8))
    for ax, (metric, label) in zip(axs, metrics, strict=False):
        for name, members in groups.items():
            vs = np.array([_num(r.get(metric)) for r in members])
            vs = vs[vs == vs]
            if vs.size:
                ax.hist(vs, bins=30, histtype="step", lw=1.4, label=name)
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=7)
    ax = axs[-1]
    names = list(groups)
    held = [np.mean([r["status"] == "ok" for r in groups[n]]) for n in names]
    ax.barh(range(len(names)), held, color="tab:blue")
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_xlim(0, 1)
    ax.set_xlabel("fraction of runs that hold the bus")
    for k, h in enumerate(held):
        ax.text(min(h, 0.85), k, f"{100 * h:.1f} %", va="center", fontsize=8)
    fig.suptitle(f"{record['spec']['name']}: {len(rows)} runs", fontsize=11)
    fig.tight_layout()
    return [_save(fig, out / "distributions.png")]
