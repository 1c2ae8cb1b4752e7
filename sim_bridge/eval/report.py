"""The eval report: OUT/report/index.html with the table and plots that compare the controllers.

Drawn from the flight logs (`sim_bridge.eval.logged`) with the run report's pieces
(`sim_bridge.scoring.report`) and the scoring's own series, so a curve and its table cell come
from one computation:
- performance-<scenario>[-n<drones>].png (thesis Fig. 4.5): speed, order Phi and formation
  error over mission time, one line per controller: the mean over seeds of each flight's
  swarm-mean, shaded from the lowest to the highest seed (a seed's curve ends with its flight);
- trajectories-<scenario>[-n<drones>].png: one panel per controller, its first seed's paths
  over the obstacles with formation snapshots;
- solve_times.png: one solve-time histogram per controller, every tick of every flight;
- swarm_size.png (thesis Fig. 4.6, a sweep only): mean order, formation error (whole
  mission, and steady: the thesis' figure), and success rate against the swarm size, one
  line per controller and scenario (the table's cells).
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from sim_bridge.eval.logged import LoggedFlight, file_safe, load_flight, load_series
from sim_bridge.scoring.metrics import ERROR_STEP_S
from sim_bridge.scoring.report import (
    SNAPSHOT_S,
    draw_solve_times,
    draw_trajectories,
    html_page,
    label_performance,
    plt,
    save,
)
from sim_bridge.scoring.series import Series, window

LINESTYLES = ("-", "--", ":", "-.")


def write_eval_report(report: Path, out: Path, rows: list[dict], cells: list[dict], table_md: str) -> Path:
    """Write the plots and index.html into `report` from the logs named in `rows` (flights.csv rows, under
    `out`); the path of index.html."""
    report.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[str, int], dict[str, list[Path]]] = {}
    for r in rows:
        if r["log"]:
            groups.setdefault((r["scenario"], int(r["drones"])), {}).setdefault(r["controller"], []).append(
                out / r["log"]
            )
    sweep = len({n for _, n in groups}) > 1
    plots: list[str] = []
    solve: dict[str, list[np.ndarray]] = {}
    for (scenario, n), by_controller in groups.items():
        tag = file_safe(f"{scenario}-n{n}" if sweep else scenario)
        title = f"{scenario}, {n} drones"
        flights = {c: [load_flight(p) for p in paths] for c, paths in by_controller.items()}
        series = {c: [load_series(p) for p in paths] for c, paths in by_controller.items()}
        plots.append(_save(_performance(series, title, flights), report, f"performance-{tag}.png"))
        plots.append(_save(_trajectories(flights, title), report, f"trajectories-{tag}.png"))
        for c, fs in flights.items():
            solve.setdefault(c, []).extend(f.solve_ms() for f in fs)
    if solve:
        plots.append(_save(_solve_times(solve), report, "solve_times.png"))
    if sweep:
        plots.append(_save(_swarm_size(cells), report, "swarm_size.png"))
    index = report / "index.html"
    plants = ", ".join(dict.fromkeys(r["plant"] for r in rows))
    links = (
        f"<p>{len(rows)} flights, plant {html.escape(plants)}: <a href='../table.csv'>table.csv</a>,"
        " <a href='../flights.csv'>flights.csv</a> (one row per flight), <a href='../flights/'>flights/</a> (their logs)</p>"
    )
    index.write_text(html_page("swarm-sil eval", markdown_to_html(table_md) + "\n" + links, plots), encoding="utf-8")
    return index


def _save(fig, report: Path, name: str) -> str:
    save(fig, report / name)
    return name


def on_grid(t: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """y (sampled at t) at each grid time: the latest sample at or before it; NaN past the last one."""
    k = np.searchsorted(t, grid + 1e-9, side="right") - 1
    out = np.where(k >= 0, y[np.clip(k, 0, len(y) - 1)], np.nan) if len(t) else np.full(len(grid), np.nan)
    return np.where(grid <= (t[-1] if len(t) else -np.inf) + 1e-9, out, np.nan)


def _across_seeds(ax, curves: list[tuple[np.ndarray, np.ndarray]], label: str) -> None:
    """Mean over seeds with a min-max band, on a common ERROR_STEP_S grid."""
    ends = [t[-1] for t, _ in curves if len(t)]
    if not ends:
        return
    grid = np.arange(0.0, max(ends) + 1e-9, ERROR_STEP_S)
    ys = np.array([on_grid(t, y, grid) for t, y in curves])
    some = np.isfinite(ys).any(axis=0)
    grid, ys = grid[some], ys[:, some]
    with np.errstate(all="ignore"):
        (line,) = ax.plot(grid, np.nanmean(ys, axis=0), lw=1.2, label=label)
        if len(curves) > 1:
            ax.fill_between(grid, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), color=line.get_color(), alpha=0.2)


def _performance(series: dict[str, list[Series]], title: str, flights: dict[str, list[LoggedFlight]]):
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for c, ss in series.items():
        label = f"{c} ({len(ss)} seeds)"
        _across_seeds(axes[0], [(s.t, s.speed.mean(axis=1)) for s in ss], label)
        _across_seeds(axes[1], [(s.t, s.order) for s in ss], label)
        _across_seeds(axes[2], [(s.t_error, s.error) for s in ss], label)
    v_ref = next(iter(flights.values()))[0].scenario.mission.speed
    axes[0].axhline(v_ref, color="k", ls=":", lw=0.8, label="v_ref")
    label_performance(axes)
    axes[0].set_title(f"{title}: speed, order and formation error (mean over seeds, band min–max)")
    fig.tight_layout()
    return fig


def _trajectories(flights: dict[str, list[LoggedFlight]], title: str):
    xy = np.concatenate([f.track.position[:, :, :2].reshape(-1, 2) for fs in flights.values() for f in fs[:1]])
    polys = next(iter(flights.values()))[0].scenario.polygons()
    xy = np.concatenate([xy, *polys]) if polys else xy
    span = np.ptp(xy, axis=0) + 1.0
    height = float(np.clip(9.0 * span[1] / span[0], 1.5, 6.0)) + 1.0  # equal axes: the panel's own shape
    fig, axes = plt.subplots(len(flights), 1, figsize=(10, height * len(flights)), squeeze=False)
    for ax, (c, fs) in zip(axes[:, 0], flights.items(), strict=True):
        f = fs[0]
        a, b, t0 = window(f.track, f.scenario)
        draw_trajectories(ax, f.track, f.scenario, a, b, t0, legend=False)
        ax.set_title(f"{title}: {c}, seed {f.seed} ({f.ended}), formation every {SNAPSHOT_S:.0f} s", fontsize=9)
    fig.tight_layout()
    return fig


def _solve_times(solve: dict[str, list[np.ndarray]]):
    fig, axes = plt.subplots(len(solve), 1, figsize=(7, 3 * len(solve)), squeeze=False)
    for ax, (c, parts) in zip(axes[:, 0], solve.items(), strict=True):
        draw_solve_times(ax, np.concatenate(parts), f"{c}: solve times")
    fig.tight_layout()
    return fig


def _swarm_size(cells: list[dict]):
    keys = ("mean_order", "mean_formation_error_m", "steady_formation_error_m", "success_rate")
    fig, axes = plt.subplots(len(keys), 1, figsize=(8, 10), sharex=True)
    scenarios = list(dict.fromkeys(c["scenario"] for c in cells))
    controllers = list(dict.fromkeys(c["controller"] for c in cells))
    colours = {c: f"C{i}" for i, c in enumerate(controllers)}
    for s_i, s in enumerate(scenarios):
        for c in controllers:
            cs = sorted(
                (x for x in cells if x["scenario"] == s and x["controller"] == c), key=lambda x: int(x["drones"])
            )
            n = [int(x["drones"]) for x in cs]
            style = {"color": colours[c], "ls": LINESTYLES[s_i % len(LINESTYLES)], "marker": "o", "ms": 3}
            for ax, key in zip(axes, keys, strict=True):
                y = [np.nan if x[key] in (None, "") else float(x[key]) for x in cs]
                ax.plot(n, y, label=f"{c}, {s}", **style)
    axes[0].set_ylabel("mean order Φ")
    axes[1].set_ylabel("formation error (m)")
    axes[2].set_ylabel("steady formation error (m)")
    axes[3].set_ylabel("success rate")
    axes[3].set_ylim(-0.05, 1.05)
    axes[3].set_xlabel("drones")
    axes[3].set_xticks(sorted({int(c["drones"]) for c in cells}))
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title("effect of the swarm size (thesis Fig. 4.6)")
    fig.tight_layout()
    return fig


def markdown_to_html(md: str) -> str:
    """table.md (a pipe table) as an HTML table: the page shows the same cells as the file."""
    lines = [ln.strip().strip("|").split("|") for ln in md.strip().splitlines()]
    head, body = lines[0], lines[2:]

    def row(cells: list[str], tag: str) -> str:
        return "<tr>" + "".join(f"<{tag}>{html.escape(x.strip())}</{tag}>" for x in cells) + "</tr>"

    return "<table>\n" + "\n".join([row(head, "th"), *(row(r, "td") for r in body)]) + "\n</table>"
