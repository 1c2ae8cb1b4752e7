"""Passage width from a ray-cast scan: what the mode switch will see."""

from __future__ import annotations

import time

import numpy as np

from companion.control.width import estimate_width
from companion.geometry import polygon_edges, ray_distances

ANGLES = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)


def scan(position, polygons, rng=None, noise=0.0, max_range=3.0):
    """Points a 72-beam lidar at `position` returns from `polygons`."""
    d = ray_distances(np.asarray(position, float), ANGLES, polygon_edges(polygons), max_range)
    if noise:
        d = d + rng.normal(0.0, noise, d.shape)
    hit = np.isfinite(d)
    return np.asarray(position, float)[:2] + d[hit, None] * np.column_stack([np.cos(ANGLES[hit]), np.sin(ANGLES[hit])])


def wall(x0, x1, y, thick=0.5, below=True):
    """A wall whose face is at y between x0 and x1 (body below or above the face)."""
    y2 = y - thick if below else y + thick
    return np.array([[x0, y], [x1, y], [x1, y2], [x0, y2]], float)


def corridor(width, x0=-10.0, x1=10.0):
    return [wall(x0, x1, 0.0, below=True), wall(x0, x1, width, below=False)]


def test_parallel_walls_give_their_separation():
    for width in (1.0, 2.0, 2.4, 4.0):
        pos = np.array([0.0, width * 0.4])
        est = estimate_width(pos, scan(pos, corridor(width)), np.array([1.0, 0.0]), 3.0)
        assert est is not None
        assert abs(est.width - width) < 0.05, (width, est.width)
        assert est.left[1] > pos[1] > est.right[1]


def test_rotated_travel_direction():
    """Same corridor turned by 30 degrees, flown along its axis."""
    a = np.deg2rad(30.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    polys = [p @ rot.T for p in corridor(2.0)]
    pos = rot @ np.array([0.0, 1.0])
    est = estimate_width(pos, scan(pos, polys), rot @ np.array([1.0, 0.0]), 3.0)
    assert est is not None and abs(est.width - 2.0) < 0.05


def test_walls_behind_are_ignored():
    # a 0.8 m choke that ends just behind the drone, a 3 m corridor ahead
    polys = [
        wall(-5.0, -0.1, 1.1),
        wall(-5.0, -0.1, 1.9, below=False),
        wall(0.0, 8.0, 0.0),
        wall(0.0, 8.0, 3.0, below=False),
    ]
    pos = np.array([0.2, 1.5])
    est = estimate_width(pos, scan(pos, polys), np.array([1.0, 0.0]), 3.0)
    assert est is not None and abs(est.width - 3.0) < 0.05
    # only the walls behind: nothing ahead to measure
    only_behind = polys[:2]
    assert estimate_width(pos, scan(pos, only_behind), np.array([1.0, 0.0]), 3.0) is None


def test_one_side_only_is_none():
    pos = np.array([0.0, 1.0])
    assert estimate_width(pos, scan(pos, [wall(-10, 10, 0.0)]), np.array([1.0, 0.0]), 3.0) is None
    assert estimate_width(pos, np.zeros((0, 2)), np.array([1.0, 0.0]), 3.0) is None


def test_points_beyond_sensing_range_are_ignored():
    pos = np.array([0.0, 1.0])
    pts = scan(pos, corridor(2.0), max_range=10.0)
    far = pts + np.array([0.0, 0.0])
    assert estimate_width(pos, far, np.array([1.0, 0.0]), 0.9) is None  # both walls 1 m away


def test_noisy_scan_stays_close():
    rng = np.random.default_rng(3)
    errors = []
    for _ in range(50):
        pos = np.array([rng.uniform(-2, 2), rng.uniform(0.8, 1.6)])
        est = estimate_width(pos, scan(pos, corridor(2.4), rng, noise=0.03), np.array([1.0, 0.0]), 3.0)
        assert est is not None
        errors.append(est.width - 2.4)
    # the nearest of noisy returns is biased low by a few cm: conservative, and small
    assert np.max(np.abs(errors)) < 0.15
    assert abs(np.mean(errors)) < 0.08


def test_lone_spurious_return_does_not_narrow_the_passage():
    pos = np.array([0.0, 1.0])
    pts = np.vstack([scan(pos, corridor(2.0)), [[1.0, 1.5]]])  # one echo in the middle of the passage
    est = estimate_width(pos, pts, np.array([1.0, 0.0]), 3.0)
    assert est is not None and abs(est.width - 2.0) < 0.05


def test_non_finite_points_are_dropped():
    pos = np.array([0.0, 1.0])
    pts = np.vstack([scan(pos, corridor(2.0)), [[np.nan, 1.0], [np.inf, 0.0], [1.0, -np.inf]]])
    est = estimate_width(pos, pts, np.array([1.0, 0.0]), 3.0)
    assert est is not None and abs(est.width - 2.0) < 0.05


def test_time_per_call_on_a_full_scan():
    """Prints the cost of one estimate on a 72-beam scan (the 10 Hz loop's budget is 100 ms)."""
    pos = np.array([0.0, 1.0])
    pts = scan(pos, corridor(2.0))
    times = []
    for _ in range(200):
        t0 = time.perf_counter()
        estimate_width(pos, pts, np.array([1.0, 0.0]), 3.0)
        times.append(time.perf_counter() - t0)
    p50, p99 = np.percentile(times, [50, 99]) * 1e3
    print(f"estimate_width on {len(pts)} points: p50 {p50:.2f} ms, p99 {p99:.2f} ms")
    assert p50 < 50.0  # generous: only catches a pathological slowdown


def test_clusters_are_sklearns_dbscan_without_importing_it():
    """The default clustering (min_samples 2) gives DBSCAN's labels, and the companion never imports sklearn
    for it (1.2 s of every companion's boot)."""
    import subprocess
    import sys

    from sklearn.cluster import DBSCAN

    from companion.control.width import cluster_labels

    rng = np.random.default_rng(3)
    for _ in range(30):
        pts = rng.uniform(-3.0, 3.0, size=(int(rng.integers(1, 73)), 2)) * rng.choice([0.1, 0.3, 1.0])
        dist = np.hypot(pts[:, None, 0] - pts[None, :, 0], pts[:, None, 1] - pts[None, :, 1])
        for min_samples in (1, 2):
            expected = DBSCAN(eps=0.4, min_samples=min_samples, metric="precomputed").fit(dist).labels_
            assert np.array_equal(cluster_labels(pts, 0.4, min_samples), expected)
    code = (
        "import sys, numpy as np; from companion.control.width import estimate_width;"
        "estimate_width(np.zeros(2), np.array([[1.0, 0.5], [1.1, 0.5], [1.0, -0.5], [1.1, -0.5]]), np.array([1.0, 0.0]), 3.0);"
        "print('sklearn' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
