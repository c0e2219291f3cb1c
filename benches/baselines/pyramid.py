"""Same-machine baselines for `cargo bench --bench pyramid`: the whole 5-level KPConv pyramid
(SPEC.md section 2, limits 40,40,60,60,60) of a closed 6 x 5 x 3 m room of 100,000 raw points,
the room of benches/pyramid.rs (`closed_room`, drawn here with numpy's generator: the same
distribution, levels within a few points of the bench's), built with

- open3d: Open3D's C++ grid subsampling (`open3d.ml.contrib.subsample`, KPConv's own code) and
  its C++ hybrid search (`NearestNeighborSearch.hybrid_search`: the points within the radius,
  nearest first, cut to the limit; KPConv's neighbour matrix), k = 1 for the upsampling;
- scipy: the same subsampling, then scipy's cKDTree (`query(k=limit, distance_upper_bound=r)`).

Each level gets its conv neighbours, its pool neighbours into the next level and the next
level's nearest point for each of its points, as the device pyramid does.

    pip install numpy scipy open3d      # Debian also needs: apt-get install libusb-1.0-0
    python3 benches/baselines/pyramid.py [REPEATS]
"""
import sys
import time

import numpy as np
import open3d as o3d
import open3d.ml.contrib as contrib
from scipy.spatial import cKDTree

DL = [0.04, 0.08, 0.16, 0.32, 0.64]
RADIUS = [0.10, 0.20, 0.96, 1.92, 3.84]
LIMIT = [40, 40, 60, 60, 60]


def closed_room(n, seed):
    rng = np.random.default_rng(seed)
    sx, sy, h = 6.0, 5.0, 3.0
    areas = np.array([sx * sy, sx * sy, sx * h, sx * h, sy * h, sy * h])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    noise = 0.01 * (rng.random(n) - 0.5)
    faces = [(sx * u, sy * v, noise), (sx * u, sy * v, h + noise), (sx * u, noise, h * v),
             (sx * u, sy + noise, h * v), (noise, sy * u, h * v), (sx + noise, sy * u, h * v)]
    points = np.zeros((n, 3), np.float32)
    for f, axes in enumerate(faces):
        on = face == f
        for axis in range(3):
            points[on, axis] = axes[axis][on]
    return points


def levels_of(raw):
    levels = [contrib.subsample(raw, sampleDl=DL[0])]
    for dl in DL[1:]:
        levels.append(contrib.subsample(levels[-1], sampleDl=dl))
    return levels


def open3d_pyramid(raw):
    levels = levels_of(raw)
    for l, support in enumerate(levels):
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(support))
        nns.hybrid_index(RADIUS[l])
        queries = [support] + ([levels[l + 1]] if l < 4 else [])
        for q in queries:
            idx, _, _ = nns.hybrid_search(o3d.core.Tensor(q), RADIUS[l], LIMIT[l])
            idx = idx.numpy()
            idx[idx < 0] = len(support)  # the shadow index
        if l < 4:
            up = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(levels[l + 1]))
            up.knn_index()
            up.knn_search(o3d.core.Tensor(support), 1)
    return [len(x) for x in levels]


def scipy_pyramid(raw):
    levels = levels_of(raw)
    for l, support in enumerate(levels):
        tree = cKDTree(support)
        queries = [support] + ([levels[l + 1]] if l < 4 else [])
        for q in queries:
            d, i = tree.query(q, k=LIMIT[l], distance_upper_bound=RADIUS[l])
            i[~(d < RADIUS[l])] = len(support)
        if l < 4:
            cKDTree(levels[l + 1]).query(support, k=1)
    return [len(x) for x in levels]


def main():
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    raw = closed_room(100_000, 3)
    for name, build in [("open3d", open3d_pyramid), ("scipy", scipy_pyramid)]:
        sizes = build(raw)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            build(raw)
            times.append(time.perf_counter() - start)
        print(f"{name}: levels of {sizes} points, median {1e3 * np.median(times):.1f} ms, "
              f"best {1e3 * min(times):.1f} ms of {repeats}")


if __name__ == "__main__":
    main()
