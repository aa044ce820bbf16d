# ruff: noqa: E501  (generated source lines)
"""The ray walk with rays stepped in lockstep (a measured variant, not the shipped walk).

Writes a variant of a commit's ``src/orchardmap/rays.py`` whose walk queues the rays that stay
two cells inside the window on every axis and steps ``LANES`` of them in lockstep, each lane's
step without a branch on the axis (the face times and cell moves updated through 0/1 bit
masks), a lane whose ray ends taking the next queued ray; the other rays go through the
one-ray loop. Then replays a recording of :mod:`bench_walk` through the variant and the
reference commit's walk, alternating, counts compared to the bit and paths within 1e-5.

Run: ``python benchmarks/diag_walk_lockstep.py BATCHES.npz [LANES]`` (base and reference:
``ORCHARDMAP_BENCH_WALK_REF``, default f0544a9; ``ORCHARDMAP_BENCH_WALK_FIRST``: replay only
the first batches; ``ORCHARDMAP_BENCH_WALK_ROUNDS``, default 3).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_walk  # noqa: E402

_QUEUE_ALLOC = ("""    big = 1e300
    for r in range(n):""", """    big = 1e300
    # rays that stay two cells inside the grid on every axis are queued for the lanes
    qf = np.empty((n, 8), np.float64)
    qi = np.empty((n, 6), np.int64)
    nq = 0
    for r in range(n):""")

_QUEUE_PUSH = ("""        cell = (cx * ny + cy) * nz + cz
        t = 0.0
        inside = True
""", """        cell = (cx * ny + cy) * nz + cz
        qx = int(math.floor((ox + t1 * dx) * inv)) - lx
        qy = int(math.floor((oy + t1 * dy) * inv)) - ly
        qz = int(math.floor((oz + t1 * dz) * inv)) - lz
        if (2 <= min(cx, qx) and max(cx, qx) < nx - 2 and 2 <= min(cy, qy)
                and max(cy, qy) < ny - 2 and 2 <= min(cz, qz) and max(cz, qz) < nz - 2):
            qf[nq, 0], qf[nq, 1], qf[nq, 2] = tmx, tmy, tmz
            qf[nq, 3], qf[nq, 4], qf[nq, 5] = tdx, tdy, tdz
            qf[nq, 6], qf[nq, 7] = t1, length
            qi[nq, 0], qi[nq, 1], qi[nq, 2], qi[nq, 3] = cell, dcx, dcy, sz
            qi[nq, 4] = end_cell
            qi[nq, 5] = 1 if (hit[r] and not clipped) else 0
            nq += 1
            continue
        t = 0.0
        inside = True
""")

_KERNEL = ("""            walk = njit(_WALK_SIGNATURE""", """            globals()["_lane_step"] = njit(inline="always", error_model="numpy")(_lane_step_py)
            walk = njit(_WALK_SIGNATURE""")

_HELPER = '''def _lane_step_py(s):  # pragma: no cover - compiled by numba
    """One voxel of a lane's ray, without a branch. ``s`` is the lane's state (tmx, tmy, tmz,
    tdx, tdy, tdz, t, t1, length, cell, dcx, dcy, dcz, end_cell, adds a hit); returns the next
    state (of no use once the ray ended), whether the ray ended in this voxel, the voxel's
    pulse slot and its path (the caller adds them: arrays passed here would be
    reference-counted at every step).
    """
    tmx, tmy, tmz, tdx, tdy, tdz, t, t1, length, cell, dcx, dcy, dcz, end_cell, hh = s
    # 0 (a cell is never 2**62), unknown to the compiler: with it the 0/1 weights below stay
    # arithmetic (the compiler makes selects, and weights it can see through, branches)
    oz = cell >> 62
    # the same choice as the one-ray walk: z if strictly first, else y if strictly before x
    ys = tmy < tmx
    mxy = tmy if ys else tmx
    zs = tmz < mxy
    tn = tmz if zs else mxy
    done = (tn >= t1) | (cell == end_cell)
    # masks on the floats' bits: all ones or 0 (``oz`` keeps the compiler from seeing selects)
    zm = -(np.int64(zs) | oz)
    ym = -(np.int64(ys) | oz) & ~zm
    xm = ~(ym | zm)
    seg = (tn - t) * length
    return ((tmx + np.int64(np.float64(tdx).view(np.int64) & xm).view(np.float64),
             tmy + np.int64(np.float64(tdy).view(np.int64) & ym).view(np.float64),
             tmz + np.int64(np.float64(tdz).view(np.int64) & zm).view(np.float64),
             tdx, tdy, tdz, tn, t1, length,
             cell + ((dcx & xm) | (dcy & ym) | (dcz & zm)), dcx, dcy, dcz, end_cell, hh),
            done, np.uint64(2 * cell), (seg if seg > 0.0 else 0.0), t)


def _walk_py('''


def variant_source(src: str, L: int) -> str:
    """``rays.py``'s text with the walk's queued rays stepped ``L`` in lockstep."""
    s = src
    for old, new in (_QUEUE_ALLOC, _QUEUE_PUSH, _KERNEL):
        assert old in s, old
        s = s.replace(old, new, 1)
    s = s.replace("def _walk_py(", _HELPER, 1)
    a = s.index("    return steps, cut, skipped, hits\n", s.index("def _walk_py("))
    code = _lockstep(L)
    return s[:a] + code + s[a:]


def _lockstep(L: int) -> str:
    def load(var,q,ind):
        return (f"{ind}{var} = (qf[{q}, 0], qf[{q}, 1], qf[{q}, 2], qf[{q}, 3], qf[{q}, 4], qf[{q}, 5], 0.0,\n"
                f"{ind}      qf[{q}, 6], qf[{q}, 7], qi[{q}, 0], qi[{q}, 1], qi[{q}, 2], qi[{q}, 3],\n"
                f"{ind}      qi[{q}, 4], qi[{q}, 5])\n")
    def add(i,ind):
        return (f"{ind}acc_pp[u{i}] += 1.0\n{ind}acc_pp[u{i} + one] += g{i}\n")
    def last(i,ind):
        # the ray's last voxel: its path ends at t1 (as in the one-ray walk)
        return (f"{ind}g{i} = (s{i}[7] - w{i}) * s{i}[8]\n{ind}g{i} = g{i} if g{i} > 0.0 else 0.0\n"
                + add(i, ind) +
                f"{ind}if s{i}[14]:\n{ind}    acc_hh[u{i}] += 1.0\n{ind}    acc_hh[u{i} + one] += g{i}\n")
    def drain(i,ind):
        return (f"{ind}while True:\n"
                f"{ind}    s{i}, d{i}, u{i}, g{i}, w{i} = _lane_step(s{i})\n"
                f"{ind}    steps += 1\n"
                f"{ind}    if d{i}:\n" + last(i, ind + "        ") + f"{ind}        break\n"
                + add(i, ind + "    "))
    code = (f"    # the queued rays, {L} in lockstep\n"
            "    one = np.uint64(1)\n"
            f"    if nq >= {L}:\n")
    for i in range(L):
        code+=load(f"s{i}",str(i),"        ")
    code+=f"        q = {L}\n        live = {L}\n        while True:\n"
    for i in range(L):
        code+=f"            s{i}, d{i}, u{i}, g{i}, w{i} = _lane_step(s{i})\n"
    code+=f"            steps += {L}\n            if not ({' | '.join(f'd{i}' for i in range(L))}):\n"
    for i in range(L):
        code+=add(i,"                ")
    code+="                continue\n"
    for i in range(L):
        code+=(f"            if d{i}:\n"+last(i,"                ")+
               f"                if q == nq:\n                    live = {i}\n                    break\n"
               +load(f"s{i}","q","                ")+"                q += 1\n"
               "            else:\n"+add(i,"                "))
    code+=("        # lane ``live`` ended with the queue empty: the lanes before it are added, those\n"
           "        # after it not yet\n")
    for i in range(L):
        code+=f"        if live < {i}:\n"
        code+=f"            if d{i}:\n"+last(i,"                ")+"            else:\n"+add(i,"                ")+drain(i,"                ")
        if i < L-1 or True:
            code+=f"        elif live > {i}:\n"+drain(i,"            ")
    code+="    else:\n        for q in range(nq):\n"+load("s0","q","            ")+drain(0,"            ")
    return code


def variant_module(lanes: int, ref: str = bench_walk.REF):
    """The lockstep variant of commit ``ref``'s walk as a module of its own."""
    return bench_walk.module_from_source(f"orchardmap_rays_lockstep{lanes}_{ref}",
                                         variant_source(bench_walk.commit_source(ref), lanes))


if __name__ == "__main__":
    lanes = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    p, b = bench_walk.load(Path(sys.argv[1]))
    b = b[:int(os.environ.get("ORCHARDMAP_BENCH_WALK_FIRST", "0")) or None]
    res = bench_walk.compare(p, b, int(os.environ.get("ORCHARDMAP_BENCH_WALK_ROUNDS", "3")),
                             mine=variant_module(lanes))
    print(json.dumps({"lanes": lanes, "batches": len(b), **res}, indent=1))
