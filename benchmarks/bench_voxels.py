"""Voxelisation throughput: VoxelAccumulator vs Open3D ``voxel_down_sample`` on the same points.

The points are canopy-like frames: 100 frames of 20 000 points, each frame a 5 m x 4 m x 4 m
block of crown moving 0.1 m along the row per frame (a 1 m/s drive at 10 Hz), so voxels are
revisited by many frames as in a drive. Ours keeps count, intensity, distinct frames and
passes and z range per voxel and streams; Open3D only averages the points of each voxel, once
on the whole cloud and once frame by frame (as a streaming build would have to call it).
Run: ``python benchmarks/run.py voxels``.
"""

from __future__ import annotations

import time

import numpy as np

from orchardmap.voxels import VoxelAccumulator

N_FRAMES = 100
PER_FRAME = 20_000


def _frames(seed: int = 0):
    g = np.random.default_rng(seed)
    out = []
    for f in range(N_FRAMES):
        xyz = np.c_[g.uniform(-2.5, 2.5, PER_FRAME), g.uniform(0, 4, PER_FRAME) + 0.1 * f,
                    g.uniform(0.5, 4.5, PER_FRAME)]
        out.append((xyz, g.integers(0, 256, PER_FRAME).astype(np.uint8)))
    return out


def _ours(frames, voxel_m: float) -> float:
    acc = VoxelAccumulator(voxel_m)
    t = time.perf_counter()
    for f, (xyz, inten) in enumerate(frames):
        acc.add(xyz, inten, f, 0)
    acc.finish(min_points=5)
    return time.perf_counter() - t


def rows() -> list[dict]:
    frames = _frames()
    n = N_FRAMES * PER_FRAME
    best = {v: min(_ours(frames, v) for _ in range(3)) for v in (0.1, 0.25, 0.5)}
    out = []
    try:
        import open3d as o3d
    except ImportError:  # the [bench] extra is optional
        o3d = None
    ref_bulk = ref_frame = None
    if o3d is not None:
        allp = np.concatenate([x for x, _ in frames])
        t_bulk = []
        t_frame = []
        for _ in range(3):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(allp))
            t = time.perf_counter()
            pc.voxel_down_sample(0.25)
            t_bulk.append(time.perf_counter() - t)
            t = time.perf_counter()
            for x, _ in frames:
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x)).voxel_down_sample(0.25)
            t_frame.append(time.perf_counter() - t)
        ref_bulk = n / min(t_bulk)
        ref_frame = n / min(t_frame)
    for v, dt in best.items():
        rate = n / dt
        row = {"figure": f"voxelise {v} m, points/s (streamed, {PER_FRAME} pts/frame)",
               "value": rate, "unit": "points/s"}
        if ref_bulk:
            row.update(reference=f"Open3D voxel_down_sample 0.25 m whole cloud {ref_bulk:,.0f}/s",
                       ratio=rate / ref_bulk)
        else:
            row.update(reference="Open3D not installed", ratio="")
        out.append(row)
    if ref_frame:
        out.append({"figure": "voxelise 0.25 m vs Open3D frame by frame", "value": n / best[0.25],
                    "unit": "points/s",
                    "reference": f"Open3D voxel_down_sample 0.25 m per frame {ref_frame:,.0f}/s",
                    "ratio": n / best[0.25] / ref_frame})
    t = time.perf_counter()
    accs = [VoxelAccumulator(v) for v in (0.1, 0.25, 0.5)]
    for f, (xyz, inten) in enumerate(frames):
        for a in accs:
            a.add(xyz, inten, f, 0)
    for a in accs:
        a.finish()
    dt3 = time.perf_counter() - t
    out.append({"figure": "three sizes (0.1/0.25/0.5 m) fed the same points, points/s",
                "value": n / dt3, "unit": "points/s",
                "reference": "sum of the three single-size runs",
                "ratio": sum(best.values()) / dt3})
    # free-space traversal: rays from the sensor (1.5 m up, moving with the frames) to the points
    ray_frames = frames[:20]
    acc = VoxelAccumulator(0.25)
    t = time.perf_counter()
    for f, (xyz, _) in enumerate(ray_frames):
        acc.add_rays(np.array([0.0, 0.1 * f - 3.0, 1.5]), xyz)
    acc.finish()
    dt = time.perf_counter() - t
    n_rays = len(ray_frames) * PER_FRAME
    out.append({"figure": "ray traversal 0.25 m (exact, add_rays), rays/s",
                "value": n_rays / dt, "unit": "rays/s",
                "reference": f"hits at 0.25 m in this run {n / best[0.25]:,.0f}/s "
                             "(OctoMap anchor: 0.2-1.3 M points/s)",
                "ratio": (n_rays / dt) / (n / best[0.25])})
    out.append({"figure": "ray traversal 0.25 m, voxel crossings per ray",
                "value": acc.stats["ray_samples"] / n_rays, "unit": "voxels", "reference": "",
                "ratio": ""})
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
