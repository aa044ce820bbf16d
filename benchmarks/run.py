"""Run every benchmarks/bench_*.py and print one table: figure, value, reference, ratio.

Each module defines ``rows() -> list[dict]`` with keys ``figure``, ``value``, ``unit``,
``reference`` (what the value is measured against, in the same run) and ``ratio``.
Usage: ``python benchmarks/run.py [NAME ...]`` (names filter the modules, e.g. ``decode``).
"""

from __future__ import annotations

import importlib.util
import json
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    return module


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:,.4g}" if abs(value) < 1e4 else f"{value:,.0f}"
    return str(value)


def main(argv: list[str]) -> int:
    sys.path.insert(0, str(HERE))
    paths = sorted(HERE.glob("bench_*.py"))
    if argv:
        paths = [p for p in paths if any(a in p.stem for a in argv)]
    rows: list[dict] = []
    failed = 0
    for path in paths:
        try:
            rows.extend(_load(path).rows())
        except Exception:  # a broken benchmark must not hide the others
            failed += 1
            traceback.print_exc()
            rows.append({"figure": f"{path.stem}: FAILED", "value": "", "unit": "",
                         "reference": "", "ratio": ""})
    headers = ["figure", "value", "unit", "reference", "ratio"]
    table = [[_fmt(r.get(h, "")) for h in headers] for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) if table else len(h)
              for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for t in table:
        print("  ".join(c.ljust(w) for c, w in zip(t, widths, strict=True)))
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / "latest.json").write_text(json.dumps(rows, indent=2, default=str))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
