"""The flight report: PNG plots of one flight and an index.html that shows them with its metrics.

Drawn from the same inputs the scoring reads (ground truth, each controller's trace), so a
SIL run and an in-process flight give the same pictures:
- trajectories.png: the paths over the obstacles, with formation snapshots at intervals;
- reconfiguration.png: kappa of every drone, and how many drones fly each mode (thesis Fig. 4.4c/d);
- performance.png: speed (mean and range), order and formation error over time (Fig. 4.5);
- solve_times.png: the histogram of the controllers' solve times, with p50 and p99.

The pieces (`draw_trajectories`, `draw_solve_times`, `label_performance`, `html_page`) draw
into a given axes or page, and the curves are `sim_bridge.scoring.series.flight_series`, so
the eval report (`sim_bridge.eval.report`) composes the same pictures across flights.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on a companion computer or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from companion.scenario import Scenario  # noqa: E402
from sim_bridge.scoring.metrics import ControllerTrace  # noqa: E402
from sim_bridge.scoring.series import flight_series, window  # noqa: E402
from sim_bridge.scoring.truth import TruthTrack  # noqa: E402

SNAPSHOT_S = 5.0
PLOTS = ("trajectories.png", "reconfiguration.png", "performance.png", "solve_times.png")
MISSION_TIME = "time in the mission (s)"


def write_report(
    out: Path, track: TruthTrack, scenario: Scenario, traces: Sequence[ControllerTrace | None], metrics: dict
) -> Path:
    """Write the plots and index.html into `out`; the path of index.html."""
    out.mkdir(parents=True, exist_ok=True)
    a, b, t0 = window(track, scenario)
    drawn = []
    for name, draw in zip(PLOTS, (_trajectories, _reconfiguration, _performance, _solve_times), strict=True):
        fig = draw(track, scenario, traces, a, b, t0)
        save(fig, out / name)
        drawn.append(name)
    index = out / "index.html"
    title = f"{scenario.name}: {metrics.get('controller', '')}, positioning {scenario.positioning.grade}"
    index.write_text(html_page(title, _metrics_table(metrics), drawn), encoding="utf-8")
    return index


def save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_trajectories(ax, track: TruthTrack, scenario: Scenario, a: int, b: int, t0: float, legend: bool = True):
    """The walls, each drone's path over samples a..b and the formation every SNAPSHOT_S."""
    for poly in scenario.polygons():
        ax.fill(poly[:, 0], poly[:, 1], color="0.75", zorder=1)
    if b >= a >= 0 and len(track.t):
        p = track.position[a : b + 1]
        for i in range(track.drones):
            ax.plot(p[:, i, 0], p[:, i, 1], lw=1.0, label=f"drone {i}", zorder=2)
        t = track.t[a : b + 1] - t0
        for s in np.arange(0.0, t[-1] + 1e-9, SNAPSHOT_S):
            k = int(np.searchsorted(t, s))
            if k < len(t):
                ax.plot(p[k, :, 0], p[k, :, 1], "o", ms=3, color="k", zorder=3)
                ax.annotate(f"{s:.0f} s", p[k, 0, :2], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    if legend and track.drones <= 10:
        ax.legend(fontsize=7, loc="upper left")


def _trajectories(track, scenario, traces, a, b, t0):
    fig, ax = plt.subplots(figsize=(10, 5))
    draw_trajectories(ax, track, scenario, a, b, t0)
    ax.set_title(f"{scenario.name}: trajectories, formation every {SNAPSHOT_S:.0f} s")
    fig.tight_layout()
    return fig


def _reconfiguration(track, scenario, traces, a, b, t0):
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    known = [tr for tr in traces if tr is not None]
    for i, tr in enumerate(traces):
        if tr is not None:
            top.plot(tr.t - t0, tr.kappa, lw=1.0, label=f"drone {i}")
    if known:
        grid = np.unique(np.concatenate([tr.t for tr in known]))
        tail = np.array([sum(bool(s[1]) for tr in known if (s := tr.at(t)) is not None) for t in grid])
        seen = np.array([sum(tr.at(t) is not None for tr in known) for t in grid])
        bottom.step(grid - t0, seen - tail, where="post", label="formation")
        bottom.step(grid - t0, tail, where="post", label="tailgating")
    top.set_ylabel("κ")
    top.set_ylim(-0.05, 1.05)
    top.legend(fontsize=7, ncol=5)
    bottom.set_ylabel("drones")
    bottom.set_xlabel(MISSION_TIME)
    bottom.legend(fontsize=7)
    top.set_title("reconfiguration: κ and drones per mode")
    fig.tight_layout()
    return fig


def _performance(track, scenario, traces, a, b, t0):
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    s = flight_series(track, scenario, traces)
    if len(s.t):
        axes[0].fill_between(s.t, s.speed.min(axis=1), s.speed.max(axis=1), alpha=0.3, label="min / max")
        axes[0].plot(s.t, s.speed.mean(axis=1), label="mean")
        axes[1].plot(s.t, s.order)
        axes[2].plot(s.t_error, s.error)
    axes[0].axhline(scenario.mission.speed, color="k", ls=":", lw=0.8, label="v_ref")
    label_performance(axes)
    axes[0].set_title("speed, order and formation error")
    fig.tight_layout()
    return fig


def label_performance(axes) -> None:
    """Axis labels of the three Fig. 4.5 panels (speed, order, formation error)."""
    axes[0].set_ylabel("speed (m/s)")
    axes[0].legend(fontsize=7)
    axes[1].set_ylabel("order Φ")
    axes[2].set_ylabel("formation error (m)")
    axes[2].set_xlabel(MISSION_TIME)


def draw_solve_times(ax, ms: np.ndarray, title: str) -> None:
    """Histogram of solve times (ms) with its p50 and p99 marked."""
    if len(ms):
        ax.hist(ms, bins=50)
        for q, style in ((50, "--"), (99, ":")):
            v = float(np.percentile(ms, q))
            ax.axvline(v, color="k", ls=style, lw=1.0, label=f"p{q} {v:.2f} ms")
        ax.legend(fontsize=8)
    ax.set_xlabel("solve time per tick (ms)")
    ax.set_ylabel("ticks")
    ax.set_title(f"{title} ({len(ms)} ticks)")


def _solve_times(track, scenario, traces, a, b, t0):
    fig, ax = plt.subplots(figsize=(7, 4))
    ms = np.concatenate([tr.solve_ms for tr in traces if tr is not None and tr.solve_ms is not None] or [np.zeros(0)])
    draw_solve_times(ax, ms, "controller solve times")
    fig.tight_layout()
    return fig


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if math.isfinite(v) else "—"
    return "—" if v is None else html.escape(str(v))


def _metrics_table(metrics: dict) -> str:
    rows = "\n".join(
        f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>"
        for k, v in metrics.items()
        if not isinstance(v, dict | list)
    )
    return f"<table>\n{rows}\n</table>"


def html_page(title: str, body: str, plots: list[str]) -> str:
    """A self-contained page: the title, `body` (HTML) and every plot as an image, in order."""
    images = "\n".join(f'<p><img src="{p}" alt="{html.escape(p)}"></p>' for p in plots)
    title = html.escape(title)
    return (
        "<!doctype html>\n<html><head><meta charset='utf-8'>"
        f"<title>{title}</title>"
        "<style>body{font-family:sans-serif;margin:2em} th{text-align:left;padding-right:2em}"
        " td{padding-right:1.5em} img{max-width:100%}</style></head><body>\n"
        f"<h1>{title}</h1>\n{body}\n{images}\n</body></html>\n"
    )
