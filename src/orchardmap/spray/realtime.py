"""Real-time scheduling for the spray loop: SCHED_FIFO, locked memory, one core.

:func:`enter_realtime` is what ``orchardmap spray --realtime`` does before it starts any thread
(threads inherit the policy, the core and the locked memory of the one that creates them):

- ``SCHED_FIFO`` at ``priority`` (1-99): the loop's wake is no longer queued behind the other
  processes of the computer, which run at normal priority;
- ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``: every page the process touches stays in
  RAM, so no cycle waits on a page coming back from swap. ``MCL_ONFAULT`` locks the pages as
  they are first touched instead of faulting in every mapping at once (without it the process
  grew from 68 to 259 MB resident: numpy's BLAS buffers, every thread stack); where the kernel
  has no ``MCL_ONFAULT`` (before Linux 4.4) the plain form is used;
- ``cpu``: the process is pinned to that core (``taskset -c``), ideally one the kernel keeps
  free of other work (``isolcpus=``).

Each step that the system does not permit (no root, no ``CAP_SYS_NICE`` / ``rtprio`` limit, no
``CAP_IPC_LOCK`` / ``memlock`` limit, a core that does not exist) is skipped and reported in the
returned messages; the loop then runs as it can. Linux only; elsewhere every step is reported as
not available.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass, field

__all__ = ["RealtimeResult", "enter_realtime", "leave_realtime", "describe_scheduling",
           "below_loop", "others_below_loop"]

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


@dataclass
class RealtimeResult:
    """What :func:`enter_realtime` got: ``fifo`` / ``locked`` / ``pinned`` and, for each step
    that failed, a message saying why and how to permit it."""

    fifo: bool = False
    locked: bool = False
    pinned: bool = False
    problems: list[str] = field(default_factory=list)
    previous: tuple | None = None  # (policy, priority, cores) before, for leave_realtime


def enter_realtime(priority: int | None = 50, cpu: int | None = None, *,
                   lock_memory: bool = True) -> RealtimeResult:
    """Put the calling thread (and the threads it starts afterwards) under ``SCHED_FIFO``
    ``priority`` (None: leave the policy), lock the process's memory and pin the thread to
    core ``cpu`` (None: leave the cores). Never raises for a step that is not permitted: see
    :class:`RealtimeResult`."""
    res = RealtimeResult()
    try:
        res.previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                        os.sched_getaffinity(0))
    except (OSError, AttributeError):
        pass
    if priority is not None and not 1 <= int(priority) <= 99:
        res.problems.append(f"real-time priority {priority}: must be 1..99")
        return res
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
            res.pinned = True
        except (OSError, AttributeError, ValueError) as exc:
            res.problems.append(f"could not pin to core {cpu} ({_why(exc)}); cores allowed: "
                                f"{_cores()}")
    try:
        if priority is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            res.fifo = True
    except PermissionError as exc:
        res.problems.append(
            f"could not take real-time priority SCHED_FIFO {priority} ({_why(exc)}): run as "
            "root, give the program CAP_SYS_NICE (setcap cap_sys_nice+ep) or the user an "
            "rtprio limit (/etc/security/limits.conf: 'USER - rtprio 99'); running at normal "
            "priority")
    except (OSError, AttributeError) as exc:
        res.problems.append(f"real-time priority not available here ({_why(exc)}); running "
                            "at normal priority")
    if lock_memory:
        err = _mlockall()
        if err is None:
            res.locked = True
        else:
            res.problems.append(
                f"could not lock the process's memory (mlockall: {err}): run as root, give the "
                "program CAP_IPC_LOCK or the user a memlock limit (ulimit -l unlimited, "
                "/etc/security/limits.conf: 'USER - memlock unlimited'); pages may be swapped "
                "out")
    return res


def leave_realtime(res: RealtimeResult) -> None:
    """Undo :func:`enter_realtime` for the calling thread (policy, priority, cores) and unlock
    the memory: what runs after the loop (scoring a simulated drive) must not hold a core at
    real-time priority."""
    if res.previous is not None:
        policy, prio, cores = res.previous
        try:
            if res.fifo:
                os.sched_setscheduler(0, policy, os.sched_param(prio))
            if res.pinned:
                os.sched_setaffinity(0, cores)
        except OSError:
            pass
    if res.locked:
        try:
            ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).munlockall()
        except (OSError, AttributeError):
            pass


def _mlockall() -> str | None:
    """None on success, else the reason."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.mlockall
    except (OSError, AttributeError) as exc:
        return f"not available ({exc})"
    for flags in (MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT, MCL_CURRENT | MCL_FUTURE):
        if fn(flags) == 0:
            return None
        errno = ctypes.get_errno()
        if errno != 22:  # EINVAL: a kernel without MCL_ONFAULT; try the plain form
            return os.strerror(errno)
    return os.strerror(ctypes.get_errno())


def _why(exc: BaseException) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


def _cores() -> str:
    try:
        return ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))
    except (OSError, AttributeError):
        return "unknown"


def describe_scheduling() -> str:
    """How the calling thread is scheduled: policy, priority or nice, allowed cores, and
    whether the memory is locked (``VmLck`` of ``/proc/self/status``)."""
    try:
        pol = os.sched_getscheduler(0)
    except (OSError, AttributeError):
        return "scheduling unknown"
    if pol in (os.SCHED_FIFO, os.SCHED_RR):
        name = "SCHED_FIFO" if pol == os.SCHED_FIFO else "SCHED_RR"
        text = f"{name} {os.sched_getparam(0).sched_priority}"
    else:
        text = f"SCHED_OTHER nice {os.nice(0)}"
    text += f", cores {_cores()}"
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    if int(line.split()[1]) > 0:
                        text += ", memory locked"
                    break
    except (OSError, ValueError):
        pass
    return text



def others_below_loop() -> list[str]:
    """Under a real-time policy, put every other thread of the process that runs at the
    calling thread's priority or above one priority below it, and return their names
    (``comm`` and thread id). Threads inherit the real-time policy and the core of the thread
    that starts them, libraries' threads too: read after :func:`enter_realtime`, the
    prescription's Parquet file leaves pyarrow's jemalloc purger (``jemalloc_bg_thd``) and its
    thread pool at the loop's priority on the loop's core, where, whenever one of them ran, a
    woken control cycle would wait for it to block (``SCHED_FIFO`` does not preempt at equal
    priority). One below, they still run ahead of every process at normal priority. Nothing
    at normal scheduling, and nothing for threads already below."""
    import threading

    try:
        fifo_rr = (os.SCHED_FIFO, os.SCHED_RR)  # absent where there is no such policy
        policy = os.sched_getscheduler(0)
        if policy not in fifo_rr:
            return []
        prio = os.sched_getparam(0).sched_priority
        low = max(os.sched_get_priority_min(policy), prio - 1)
        me = threading.get_native_id()
        tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
    except (OSError, AttributeError, ValueError):
        return []
    if low >= prio:
        return []
    moved = []
    for tid in tids:
        if tid == me:
            continue
        try:
            pol = os.sched_getscheduler(tid)
            if pol in fifo_rr and os.sched_getparam(tid).sched_priority >= prio:
                os.sched_setscheduler(tid, pol, os.sched_param(low))
                moved.append(f"{_comm(tid)} {tid}")
        except OSError:  # the thread ended meanwhile
            continue
    return moved


def _comm(tid: int) -> str:
    try:
        with open(f"/proc/self/task/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return "thread"


def below_loop() -> None:
    """Under a real-time policy, put the calling thread one priority below the loop (it
    inherited the loop's): a helper thread of the loop's process (the status printer) then
    never runs ahead of a woken control cycle on its core. Nothing at normal scheduling."""
    try:
        policy = os.sched_getscheduler(0)
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            prio = os.sched_getparam(0).sched_priority
            lowest = os.sched_get_priority_min(policy)
            os.sched_setscheduler(0, policy, os.sched_param(max(lowest, prio - 1)))
    except (OSError, AttributeError):
        pass
