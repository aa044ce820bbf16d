"""A farm build whose parts end in a forced order on worker processes (the test farm's
together-build, tests/conftest.py): part 0, the first submitted, ends last, after every other
part, so the build must put the parts back in their order whatever order they end in.

:func:`first_part_last` stands in for :func:`orchardmap.parallel.run_tasks` during the build;
the workers import this module (the test process's ``sys.path`` is theirs).
"""

from __future__ import annotations

import time
from pathlib import Path

#: seconds part 0 waits at most for the others (then it runs, and the order check fails)
WAIT_S = 900.0


def build_part_last_if_first(task: dict) -> dict:
    """:func:`orchardmap.farm.build.build_part_task`; part 0 first waits until every other
    part's summary is in the build's parts folder (``.work/blocks/<block>/<drive>/``)."""
    from orchardmap.farm.build import build_part_task

    if task["index"] == 0:
        parts = Path(task["out"]).parents[1]
        end = time.monotonic() + WAIT_S
        while (len(list(parts.glob("*/*/summary.json"))) < task["parts"] - 1
               and time.monotonic() < end):
            time.sleep(0.1)
    return build_part_task(task)


def first_part_last(run_tasks, order: list[int]):
    """A ``run_tasks`` that runs :func:`build_part_last_if_first` on ``run_tasks`` and notes
    in ``order`` the order the parts ended in."""

    def run(fn, tasks, **kw):
        tasks = [dict(t, parts=len(tasks)) for t in tasks]
        for k, out in run_tasks(build_part_last_if_first, tasks, **kw):
            order.append(k)
            yield k, out

    return run
