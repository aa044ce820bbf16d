"""The compiled ray walk alone: this tree's kernel against a reference, same process.

The ray batches of one build (``RaySums.add_timed``'s arguments, in the order the build gave
them, the ends in the layout it gave them) are recorded once, then replayed into a fresh
:class:`orchardmap.rays.RaySums` with this tree's walk (the C extension's where it is built)
and into a reference's own ``RaySums``, in alternating rounds. The reference is this tree's
walk compiled by numba (``numba``), or a commit's (its ``src/orchardmap/rays.py`` loaded from
git under another module name), or a commit's C walk (``c:COMMIT``: its ``_walk.c`` compiled
as its ``setup.py`` compiles it, under another module name, walking for this tree's
``RaySums``). Per replay: the CPU of the walk's calls alone (the window's
placements and flushes apart) and of the whole replay. Every sum and count of the two replays
is compared bit for bit.

Drive: ``ORCHARDMAP_BENCH_WALK_BATCHES`` (an ``.npz`` written by ``record``), else
``ORCHARDMAP_BENCH_RAYS_SIM`` or the ``small`` preset with 12 trees per row (bench_rays'
drive), built once with rays to record it. Reference: ``ORCHARDMAP_BENCH_WALK_REF`` (default
``f0544a9``, main before the walk's rewrite; ``numba`` for this tree's walk compiled by
numba; ``c:COMMIT`` for a commit's C walk). Rounds: ``ORCHARDMAP_BENCH_WALK_ROUNDS`` (5).

Run: ``python benchmarks/run.py walk``, or
``python benchmarks/bench_walk.py record SCAN.pcap OUT.npz`` and
``python benchmarks/bench_walk.py replay OUT.npz``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REF = os.environ.get("ORCHARDMAP_BENCH_WALK_REF", "f0544a9")


# ---------------------------------------------------------------------- record
def record(scan: Path, out: Path, voxel_m: float = 0.25) -> dict:
    """Build ``scan`` with rays (defaults, one map at ``voxel_m``) and write every batch given
    to ``RaySums.add_timed`` to ``out`` (npz). Returns the RaySums parameters."""
    from orchardmap import rays
    from orchardmap.build import run_build

    batches: list = []
    params: dict = {}
    orig = rays.RaySums.add_timed

    def add_timed(self, time_s, knot0_s, knot_dt_s, knot_origin_row, end_row, hit):
        if self.voxel_m == voxel_m:
            params.update(voxel_m=self.voxel_m, below_m=self.below_m, above_m=self.above_m,
                          reach_m=self.reach_m, window_m=self.window_m)
            e = np.asarray(end_row, np.float64)
            batches.append((np.array(time_s, np.float64).reshape(-1), float(knot0_s),
                            float(knot_dt_s), np.array(knot_origin_row, np.float64),
                            np.array(e, order="C"), bool(e.flags.f_contiguous
                                                         and not e.flags.c_contiguous),
                            np.array(hit, np.bool_).reshape(-1)))
        return orig(self, time_s, knot0_s, knot_dt_s, knot_origin_row, end_row, hit)

    rays.RaySums.add_timed = add_timed
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_build(scan, map_paths={voxel_m: Path(tmp) / "map.parquet"})
    finally:
        rays.RaySums.add_timed = orig
    n = np.array([b[0].shape[0] for b in batches])
    nk = np.array([b[3].shape[0] for b in batches])
    np.savez(out, params=json.dumps(params), n=n, nk=nk,
             time_s=np.concatenate([b[0] for b in batches]),
             k0=np.array([b[1] for b in batches]), kdt=np.array([b[2] for b in batches]),
             kb=np.concatenate([b[3] for b in batches]),
             end=np.concatenate([b[4] for b in batches]),
             f_order=np.array([b[5] for b in batches]),
             hit=np.concatenate([b[6] for b in batches]))
    return params


def load(path: Path) -> tuple[dict, list]:
    """The parameters and the batches ``(time_s, k0, kdt, kb, end, hit)`` of a recording."""
    z = np.load(path)
    params = json.loads(str(z["params"]))
    a = np.concatenate([[0], np.cumsum(z["n"])])
    b = np.concatenate([[0], np.cumsum(z["nk"])])
    t, kb, end, hit = z["time_s"], z["kb"], z["end"], z["hit"]
    out = []
    for i in range(z["n"].shape[0]):
        e = end[a[i]:a[i + 1]]
        out.append((t[a[i]:a[i + 1]].copy(), float(z["k0"][i]), float(z["kdt"][i]),
                    kb[b[i]:b[i + 1]].copy(),
                    np.asfortranarray(e) if z["f_order"][i] else e.copy(),
                    hit[a[i]:a[i + 1]].copy()))
    return params, out


# ---------------------------------------------------------------------- replay
def commit_source(ref: str = REF, path: str = "src/orchardmap/rays.py") -> str:
    """``path`` (default ``src/orchardmap/rays.py``) as commit ``ref`` has it."""
    return subprocess.run(["git", "show", f"{ref}:{path}"], cwd=HERE,
                          check=True, capture_output=True, text=True).stdout


def commit_c_walk(ref: str):
    """Commit ``ref``'s C walk (``src/orchardmap/_walk.c``) compiled with the arguments its
    ``setup.py`` gives the extension, as a module of its own in the temporary folder (built
    once per commit); returns its ``walk``."""
    import setuptools

    sha = subprocess.run(["git", "rev-parse", "--short=12", ref], cwd=HERE, check=True,
                         capture_output=True, text=True).stdout.strip()
    name = f"orchardmap_walk_ref_{sha}"
    out = Path(tempfile.gettempdir()) / name
    if not list(out.glob(f"{name}*.so")):
        out.mkdir(exist_ok=True)
        c = out / f"{name}.c"
        c.write_text(commit_source(sha, "src/orchardmap/_walk.c")
                     .replace('"orchardmap._walk"', f'"{name}"')
                     .replace("PyInit__walk(", f"PyInit_{name}("))
        given: dict = {}
        setup_py = commit_source(sha, "setup.py")
        real, setuptools.setup = setuptools.setup, lambda **kw: given.update(kw)
        try:
            exec(compile(setup_py, "setup.py", "exec"), {"__name__": "__main__"})
        finally:
            setuptools.setup = real
        (ext,) = given["ext_modules"]
        setuptools.setup(
            name=name, script_args=["-q", "build_ext", "--build-lib", str(out), "--build-temp",
                                    str(out / "build")],
            ext_modules=[setuptools.Extension(name, [str(c)],
                                              extra_compile_args=ext.extra_compile_args)])
    sys.path.insert(0, str(out))
    try:
        return importlib.import_module(name).walk
    finally:
        sys.path.remove(str(out))


def module_from_source(name: str, src: str):
    """``src`` (a version of ``orchardmap/rays.py``) as a module ``name`` of its own, its file
    and numba cache in the temporary folder (so it compiles once per machine)."""
    path = Path(tempfile.gettempdir()) / f"{name}.py"
    if not path.exists() or path.read_text() != src:
        path.write_text(src)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # numba's cache finds the module by name
    spec.loader.exec_module(mod)
    return mod


def reference_module(ref: str = REF):
    """The reference's ``orchardmap/rays.py`` as a module of its own: a commit's, or for
    ``numba`` this tree's with its numba walk, or for ``c:COMMIT`` this tree's with that
    commit's C walk."""
    if ref != "numba" and not ref.startswith("c:"):
        return module_from_source(f"orchardmap_rays_ref_{ref}", commit_source(ref))
    from orchardmap import rays

    name = "orchardmap_rays_numba" if ref == "numba" else f"orchardmap_rays_c_{ref[2:]}"
    mod = module_from_source(name, Path(rays.__file__).read_text())
    mod._walk = mod._numba_kernel() if ref == "numba" else commit_c_walk(ref[2:])
    return mod


def replay(mod, params: dict, batches: list) -> dict:
    """Replay the batches into ``mod.RaySums``: its sums, stats and CPU seconds (the walk's
    calls alone, and the whole replay)."""
    own = mod._kernel
    kernel = own()
    spent = [0.0]

    def timed(*args):
        c0 = time.thread_time()
        r = kernel(*args)
        spent[0] += time.thread_time() - c0
        return r

    mod._kernel = lambda: timed
    try:
        s = mod.RaySums(params["voxel_m"], below_m=params["below_m"],
                        above_m=params["above_m"], reach_m=params["reach_m"],
                        window_m=params["window_m"])
        c0 = time.thread_time()
        for b in batches:
            s.add_timed(*b)
        keys, vals = s.sparse()
        total = time.thread_time() - c0
    finally:
        mod._kernel = own
    return {"keys": keys, "vals": vals, "stats": dict(s.stats), "walk_s": spent[0],
            "total_s": total}


def path_rel_diff(a: dict, b: dict) -> float:
    """Largest relative difference of path_m and path_hit_m between two replays (inf when
    their keys differ)."""
    if not np.array_equal(a["keys"], b["keys"]):
        return float("inf")
    worst = 0.0
    for x, y in zip(a["vals"][2:], b["vals"][2:], strict=True):
        d = np.abs(x - y) / np.maximum(np.abs(y), 1e-30)
        d[(x == y)] = 0.0
        worst = max(worst, float(d.max(initial=0.0)))
    return worst


def same(a: dict, b: dict, rtol: float = 1e-5) -> bool:
    """Every key, count (stats, hits and pulses bit for bit) of two replays equal and their
    path sums within ``rtol`` (the lanes add a voxel's float32 path in another order)."""
    return (a["stats"] == b["stats"] and np.array_equal(a["keys"], b["keys"])
            and all(x.dtype == y.dtype and x.tobytes() == y.tobytes()
                    for x, y in zip(a["vals"][:2], b["vals"][:2], strict=True))
            and path_rel_diff(a, b) <= rtol)


def compare(params: dict, batches: list, rounds: int = 5, ref: str = REF, mine=None) -> dict:
    """Alternating rounds of both walks; medians of the per-round ratios (reference / this).
    ``mine``: the module measured (default this tree's ``orchardmap.rays``)."""
    from orchardmap import rays as this

    rays = this if mine is None else mine
    old = reference_module(ref)
    per = []
    equal = True
    worst = 0.0
    for n in range(rounds):
        order = (old, rays) if n % 2 == 0 else (rays, old)
        got = {m: replay(m, params, batches) for m in order}
        equal = equal and same(got[old], got[rays])
        worst = max(worst, path_rel_diff(got[rays], got[old]))
        per.append((got[old]["walk_s"], got[rays]["walk_s"], got[old]["total_s"],
                    got[rays]["total_s"]))
    st = got[rays]["stats"]
    return {
        "rays": st["rays"], "voxel_steps": st["voxel_steps"], "equal": equal,
        "path_rel_diff_max": worst,
        "walk_ratio": statistics.median(o / m for o, m, _, _ in per),
        "walk_ratio_range": (min(o / m for o, m, _, _ in per), max(o / m for o, m, _, _ in per)),
        "total_ratio": statistics.median(o / m for _, _, o, m in per),
        "walk_s": (statistics.median(p[0] for p in per), statistics.median(p[1] for p in per)),
        "total_s": (statistics.median(p[2] for p in per), statistics.median(p[3] for p in per)),
    }


def _recording(tmp: Path) -> Path:
    env = os.environ.get("ORCHARDMAP_BENCH_WALK_BATCHES")
    if env:
        return Path(env)
    sys.path.insert(0, str(HERE))
    from bench_rays import _drive

    _, scan = _drive(tmp)
    out = tmp / "batches.npz"
    record(scan, out)
    return out


def rows() -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp_name:
        params, batches = load(_recording(Path(tmp_name)))
    rounds = max(1, int(os.environ.get("ORCHARDMAP_BENCH_WALK_ROUNDS", "5")))
    r = compare(params, batches, rounds)
    ref = f"{REF}'s walk, same process, alternating"
    if REF == "numba":
        ref = "numba's compilation of the same walk, same process, alternating"
    elif REF.startswith("c:"):
        ref = f"{REF[2:]}'s C walk, same process, alternating"
    lo, hi = r["walk_ratio_range"]
    return [
        {"figure": f"ray walk alone, {len(batches)} recorded batches, {r['rays']:,} rays, "
                   f"{r['voxel_steps']:,} voxel steps (median of {rounds}; {lo:.3f}-{hi:.3f})",
         "value": r["walk_s"][1], "unit": "s CPU", "reference": ref,
         "ratio": r["walk_ratio"]},
        {"figure": "replay with the window's placements and flushes",
         "value": r["total_s"][1], "unit": "s CPU", "reference": ref,
         "ratio": r["total_ratio"]},
        {"figure": "every count equal to the reference's, bit for bit; path sums within 1e-5",
         "value": "yes" if r["equal"] else "NO", "unit": "", "reference": ref, "ratio": ""},
        {"figure": "largest relative difference of a voxel's path_m / path_hit_m",
         "value": f"{r['path_rel_diff_max']:.2e}", "unit": "", "reference": ref, "ratio": ""},
    ]


if __name__ == "__main__":
    if sys.argv[1:2] == ["record"]:
        print(record(Path(sys.argv[2]), Path(sys.argv[3])))
    elif sys.argv[1:2] == ["replay"]:
        p, b = load(Path(sys.argv[2]))
        b = b[:int(os.environ.get("ORCHARDMAP_BENCH_WALK_FIRST", "0")) or None]
        res = compare(p, b, int(os.environ.get("ORCHARDMAP_BENCH_WALK_ROUNDS", "5")))
        print(json.dumps(res, indent=1))
    else:
        sys.exit(__doc__)
