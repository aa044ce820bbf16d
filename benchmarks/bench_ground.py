"""Ground split: F1 against the simulator's labels and time per frame, ours vs Open3D.

Frames: a simulated drive, decoded by our RS-16 decoder, range filter 0.2-20 m, float32 (N, 3)
as the build passes them:
``ORCHARDMAP_BENCH_SIM`` = an existing ``orchardmap simulate`` output folder to reuse, else
the preset ``ORCHARDMAP_BENCH_PRESET`` (default ``small``; ``paper`` takes minutes) is simulated
into a temporary folder. Truth: label 1 (ground, grass included)
is ground; trunk, canopy and weed are not ("strict"). The paper's threshold keeps low weeds with
the ground, so F1 with weeds counted as ground is given too.

Compared on the same frames (``ORCHARDMAP_BENCH_GROUND_FRAMES`` frames spread over the drive,
default 20, for the slow paper-parameter runs; ours runs on all of them):

- Open3D ``segment_plane`` with the paper's parameters (ransac_n 50, 10 000 iterations, 0.2 m),
  and with ransac_n 3;
- ours, ``method="paper"`` (the same algorithm in numpy, batched) with 50 and 3;
- ours, ``method="constrained"`` (default), frame to frame with :class:`GroundTracker`.

Also measured: the fraction of random 50- and 3-point samples that are all ground, and per
method the fraction of frames whose own F1 is below 0.9 (the paper's parameters either find
the ground or a plane tilted into the crowns, so few frames make a noisy mean).
Times are CPU seconds (``time.process_time``) per frame, so other jobs on the machine do not
count. Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/run.py ground``.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from orchardmap.geo.frames import mount_rotation
from orchardmap.ground import GroundTracker, segment_ground


def _load_frames(folder: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    from orchardmap.sensors import iter_frames

    labels = np.load(folder / "labels.npy")
    out = []
    for fr in iter_frames(folder / "scan.pcap"):
        r = fr["range_m"]
        fr = fr[(r >= 0.2) & (r <= 20.0)]
        if len(fr) < 1000:
            continue
        lab = labels[fr["packet"], fr["slot"]]
        out.append((np.c_[fr["x"], fr["y"], fr["z"]].astype(np.float32), lab))
    return out


def _frames() -> tuple[str, list]:
    env = os.environ.get("ORCHARDMAP_BENCH_SIM")
    if env:
        return Path(env).name, _load_frames(Path(env))
    from orchardmap.simulate.drive import simulate_drive
    from orchardmap.simulate.presets import preset

    name = os.environ.get("ORCHARDMAP_BENCH_PRESET", "small")
    with tempfile.TemporaryDirectory() as tmp:
        simulate_drive(tmp, preset(name))
        return f"{name} preset", _load_frames(Path(tmp))


def _f1_of(tp: int, fp: int, fn: int) -> float:
    return 2 * tp / max(1, 2 * tp + fp + fn)


def _f1(pairs) -> dict:
    """F1 over all points of all frames (strict, weeds as ground) and failed frames.

    A frame fails when its own strict F1 is below 0.9 (a plane through the canopy).
    """
    out = {}
    failed = 0
    for name, truth_fn in (("strict", lambda lab: lab == 1),
                           ("weeds as ground", lambda lab: (lab == 1) | (lab == 4))):
        tp = fp = fn = 0
        for pred, lab in pairs:
            valid = lab != 0
            t = truth_fn(lab)[valid]
            p = pred[valid]
            a, b, c = (np.count_nonzero(p & t), np.count_nonzero(p & ~t),
                       np.count_nonzero(~p & t))
            tp, fp, fn = tp + a, fp + b, fn + c
            if name == "strict" and _f1_of(a, b, c) < 0.9:
                failed += 1
        out[name] = _f1_of(tp, fp, fn)
    out["failed"] = failed / max(1, len(pairs))
    return out


def _pure_fraction(frames, n: int, draws: int = 20000, seed: int = 0) -> float:
    g = np.random.default_rng(seed)
    fr = []
    for _, lab in frames:
        idx = g.integers(0, len(lab), size=(draws // len(frames) + 1, n))
        fr.append(np.all(lab[idx] == 1, axis=1))
    return float(np.mean(np.concatenate(fr)))


def rows() -> list[dict]:
    source, frames = _frames()
    n_sub = int(os.environ.get("ORCHARDMAP_BENCH_GROUND_FRAMES", "20"))
    sub = [frames[i] for i in np.linspace(0, len(frames) - 1, min(n_sub, len(frames))).astype(int)]
    up = mount_rotation(-45.0, 0.0, 0.0).T @ np.array([0.0, 0.0, 1.0])
    results: dict[str, tuple[dict, float, int]] = {}

    t = time.process_time()
    tr = GroundTracker(up, seed=0)
    ours = [(tr.segment(x).is_ground, lab) for x, lab in frames]
    results["ours constrained (all frames)"] = (_f1(ours), (time.process_time() - t) / len(frames),
                                                len(frames))
    t = time.process_time()
    tr = GroundTracker(up, seed=0)
    ours_sub = [(tr.segment(x).is_ground, lab) for x, lab in sub]
    t_ours_sub = (time.process_time() - t) / len(sub)
    results["ours constrained (same frames)"] = (_f1(ours_sub), t_ours_sub, len(sub))
    for n in (50, 3):
        t = time.process_time()
        res = [(segment_ground(x, method="paper", ransac_n=n, seed=k).is_ground, lab)
               for k, (x, lab) in enumerate(sub)]
        dt = (time.process_time() - t) / len(sub)
        results[f"ours paper-literal ransac_n={n}"] = (_f1(res), dt, len(sub))
    try:
        import open3d as o3d
    except ImportError:  # the [bench] extra is optional
        o3d = None
    if o3d is not None:
        o3d.utility.random.seed(0)
        sub64 = [(x.astype(np.float64), lab) for x, lab in sub]  # what Open3D takes
        for n in (50, 3):
            pairs = []
            t = time.process_time()
            for x, lab in sub64:
                pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x))
                _, inl = pc.segment_plane(distance_threshold=0.2, ransac_n=n, num_iterations=10000)
                m = np.zeros(len(x), bool)
                m[np.asarray(inl, dtype=np.int64)] = True
                pairs.append((m, lab))
            results[f"Open3D segment_plane ransac_n={n}"] = (
                _f1(pairs), (time.process_time() - t) / len(sub), len(sub))

    ref_name = "Open3D segment_plane ransac_n=50"
    ref = results.get(ref_name)
    out = []
    for name, (f1, dt, nfr) in results.items():
        out.append({"figure": f"ground F1 strict, {name} [{source}, {nfr} frames]",
                    "value": round(f1["strict"], 4), "unit": "F1",
                    "reference": f"{ref_name}: {ref[0]['strict']:.4f}" if ref else "target 0.97",
                    "ratio": f1["strict"] / ref[0]["strict"] if ref else f1["strict"] / 0.97})
        out.append({"figure": f"ground F1 weeds as ground, {name}", "value": round(
            f1["weeds as ground"], 4), "unit": "F1", "reference": "", "ratio": ""})
        out.append({"figure": f"frames with F1 < 0.9, {name}", "value": round(f1["failed"], 3),
                    "unit": "fraction", "reference": "", "ratio": ""})
        out.append({"figure": f"ground time per frame, {name}", "value": dt * 1e3, "unit": "ms",
                    "reference": f"{ref_name}: {ref[1] * 1e3:.1f} ms" if ref else "",
                    "ratio": dt / ref[1] if ref else ""})
    share = np.mean(np.concatenate([lab for _, lab in frames]) == 1)
    for n in (50, 3):
        out.append({"figure": f"random {n}-point samples that are all ground", "value":
                    _pure_fraction(frames, n), "unit": "fraction",
                    "reference": f"ground share {share:.3f}", "ratio": ""})
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
