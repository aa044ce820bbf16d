"""The rays' pose work per frame, posed together against posed apart, in one build.

A build with rays of the drive in ``DIR`` (an ``orchardmap simulate`` folder; the bench's
drive is the ``small`` preset with 12 trees per row) in which, for every frame with kept
returns and no-return firings all kept, two ways of posing the frame run one after the
other (their order alternating by frame), each timed in the thread's CPU:

- apart (the build before ``_Accumulate._poses``): ``georeference_points`` for the frame's
  returns, ``georeference_points`` for the no-return firings (directions × range maximum),
  ``_lidar_origin_knots`` for the ray origins;
- together (``_Accumulate._poses``): one ``knot_transforms`` call for the three knot sets,
  then the no-return firings transformed on their share.

Both must give the same coordinates, validity and origin knots to the bit (asserted). Prints
the CPU seconds of each over the build.

Usage::

    PYTHONPATH=src python benchmarks/diag_ray_poses.py DIR
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import orchardmap.build as B
from orchardmap.config import BuildConfig, merge_overrides
from orchardmap.georef import georeference_on_knots, georeference_points


def main(drive: Path) -> None:
    tot = {"apart": 0, "together": 0, "frames": 0}
    poses = B._Accumulate._poses

    def apart(self, p, idx, fn, t_nr, d):
        g = dict(mount_rotation=self.geo.r_mount, lever_arm_m=self.geo.lever_arm_m,
                 row_angle_deg=self.row_angle, attitude=fn)
        r = georeference_points(p.xyz, p.time_s, self.traj, index=idx, **g)
        e, _ = georeference_points(d, t_nr, self.traj, **g)
        tk = p.time_s[p.keep]
        span = np.array([min(t_nr.min(), tk.min()), max(t_nr.max(), tk.max())])
        return r, e, B._lidar_origin_knots(span, self.traj, self.geo, self.row_angle, fn)

    def together(self, p, idx, fn, t_nr, d):
        r = poses(self, p, idx, fn)
        kn, m, b, kv, o = p.ray_poses
        e, _ = georeference_on_knots(d, t_nr, kn, m, b, kv)
        return r, e, o

    def timed(self, p, idx, fn):
        if p.nr_time_s is not None and p.nr_time_s.size and p.nr_keep.all() and p.keep.any():
            t_nr, d = p.nr_time_s, p.nr_dir * np.float32(self.rmax)
            res = {}
            for f in (apart, together) if tot["frames"] % 2 else (together, apart):
                c = time.thread_time_ns()
                res[f.__name__] = f(self, p, idx, fn, t_nr, d)
                tot[f.__name__] += time.thread_time_ns() - c
            a, t = res["apart"], res["together"]
            assert np.array_equal(a[0][0], t[0][0], equal_nan=True)
            assert np.array_equal(a[0][1], t[0][1])
            assert np.array_equal(a[1], t[1], equal_nan=True)
            if t[2] is not None:
                assert a[2][:2] == t[2][:2] and np.array_equal(a[2][2], t[2][2])
            tot["frames"] += 1
        return poses(self, p, idx, fn)

    B._Accumulate._poses = timed
    cfg = merge_overrides(BuildConfig(), {"voxels": {"rays": True}})
    with tempfile.TemporaryDirectory() as tmp:
        B.run_build(drive / "scan.pcap", config=cfg, map_paths={0.25: Path(tmp) / "m.parquet"})
    print(f"{tot['frames']} frames, equal to the bit; CPU s posed apart "
          f"{tot['apart'] / 1e9:.3f}, together {tot['together'] / 1e9:.3f}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
