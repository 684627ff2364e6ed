"""Real-time setup of the loop's own thread and process, done once at start, outside the loop:
``apply_realtime()`` applies SCHED_FIFO (with SCHED_RESET_ON_FORK), CPU affinity, mlockall, the timer
slack and a frozen gc, reports each step as applied or not, and is fatal only with ``require=True``;
``restore()`` undoes it and ``reset_child_scheduling()`` is for children. Lifecycle side. The steps,
their scope, the rules for the caller (which thread, when, children) and the permissions:
docs/realtime.md.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import resource

from tdfh_rt.errors import SetupError

__all__ = ["RealtimeError", "apply_realtime", "describe", "restore", "reset_child_scheduling",
           "STEPS", "DEFAULT_TIMER_SLACK_NS"]

#: report keys, in display order
STEPS = ("sched_fifo", "affinity", "mlockall", "timer_slack", "gc")

_LABELS = {"sched_fifo": "SCHED_FIFO", "affinity": "CPU affinity", "mlockall": "mlockall",
           "timer_slack": "timer slack", "gc": "gc freeze"}

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
#: the kernel's default timer slack for a normal thread, 50 us
DEFAULT_TIMER_SLACK_NS = 50_000

_libc = None
#: what the last apply_realtime() changed, for restore(); one entry per step that applied
_saved: dict = {}


class RealtimeError(SetupError, RuntimeError):
    """A required real-time step failed. ``steps`` names the failed steps, ``report`` is the full report."""

    where = "realtime.require_realtime"

    def __init__(self, steps: list[str], report: dict):
        self.steps = list(steps)
        self.report = report
        lines = [line for line in describe(report) if any(line.startswith(_label(report, s))
                                                          for s in steps)]
        super().__init__("real-time setup required but failed: " + "; ".join(lines))


# ------------------------------------------------------------------------------ internals

def _c():
    global _libc
    if _libc is None:
        lib = ctypes.CDLL(None, use_errno=True)  # the process's global symbols include libc's
        lib.mlockall.argtypes = [ctypes.c_int]
        lib.mlockall.restype = ctypes.c_int
        lib.munlockall.argtypes = []
        lib.munlockall.restype = ctypes.c_int
        lib.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong,
                              ctypes.c_ulong]
        lib.prctl.restype = ctypes.c_int
        _libc = lib
    return _libc


def _errname(code: int) -> str:
    return errno.errorcode.get(code, str(code))


def _reason(code: int, detail: str = "") -> str:
    if code in (errno.EPERM, errno.EACCES):
        text = f"not permitted ({_errname(code)})"
    elif code == errno.ENOMEM:
        text = "not permitted (ENOMEM)"  # mlockall: RLIMIT_MEMLOCK too small
    elif code == errno.EINVAL:
        text = "invalid argument (EINVAL)"
    else:
        text = f"failed ({_errname(code)}: {os.strerror(code)})"
    return f"{text}: {detail}" if detail else text


def _limit(name: int) -> str:
    soft, _hard = resource.getrlimit(name)
    return "infinity" if soft == resource.RLIM_INFINITY else str(soft)


def _cpu_list(cpus) -> str:
    """[0, 1, 2, 5] -> '0-2,5'"""
    cpus = sorted(set(cpus))
    out, i = [], 0
    while i < len(cpus):
        j = i
        while j + 1 < len(cpus) and cpus[j + 1] == cpus[j] + 1:
            j += 1
        out.append(str(cpus[i]) if i == j else f"{cpus[i]}-{cpus[j]}")
        i = j + 1
    return ",".join(out)


def _online_cpus() -> set[int]:
    try:
        with open("/sys/devices/system/cpu/online") as f:
            text = f.read().strip()
        out: set[int] = set()
        for part in text.split(","):
            a, _, b = part.partition("-")
            out.update(range(int(a), int(b or a) + 1))
        if out:
            return out
    except (OSError, ValueError):
        pass
    return set(range(os.cpu_count() or 1))


def _get_slack() -> int:
    return int(_c().prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))


def _set_slack(ns: int) -> None:
    if _c().prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))


def _vmlck_kib() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def _label(report: dict, step: str) -> str:
    if step == "sched_fifo":
        prio = report.get(step, {}).get("priority")
        return "SCHED_FIFO" if prio is None else f"SCHED_FIFO priority {prio}"
    return _LABELS[step]


# ------------------------------------------------------------------------------------- steps

def _step_sched_fifo(priority: int, reset_on_fork: bool) -> dict:
    if priority is None:
        return {"applied": False, "priority": None, "reason": "not requested"}
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    out = {"applied": False, "priority": priority}
    if not isinstance(priority, int) or isinstance(priority, bool) or not lo <= priority <= hi:
        out["reason"] = _reason(errno.EINVAL, f"priority must be an integer {lo}-{hi}")
        return out
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except OSError as e:
        detail = ""
        if e.errno == errno.EPERM:
            detail = (f"RLIMIT_RTPRIO is {_limit(resource.RLIMIT_RTPRIO)}, need >= {priority} "
                      "(systemd: LimitRTPRIO=) or CAP_SYS_NICE")
        out["reason"] = _reason(e.errno, detail)
        return out
    _saved.setdefault("sched_fifo", before)
    out.update(applied=True, reset_on_fork=bool(reset_on_fork))
    return out


def _step_affinity(cpus) -> dict:
    before = sorted(os.sched_getaffinity(0))
    if cpus is None:
        return {"applied": False, "reason": "not requested", "cpus": before}
    wanted = sorted(set(int(c) for c in cpus))
    out = {"applied": False, "cpus": wanted}
    if not wanted or wanted[0] < 0:
        out["reason"] = _reason(errno.EINVAL, "need a non-empty list of CPU numbers >= 0")
        return out
    try:
        os.sched_setaffinity(0, wanted)
    except (OSError, ValueError) as e:
        code = getattr(e, "errno", None) or errno.EINVAL
        detail = (f"CPUs {_cpu_list(wanted)} not available (online: {_cpu_list(_online_cpus())})"
                  if code == errno.EINVAL else "")
        out["reason"] = _reason(code, detail)
        return out
    _saved.setdefault("affinity", before)
    now = sorted(os.sched_getaffinity(0))
    if now != wanted:  # the kernel kept only the CPUs that exist and are allowed
        out.update(cpus=now, reason=_reason(errno.EINVAL, f"only CPUs {_cpu_list(now)} of "
                                            f"{_cpu_list(wanted)} are available"))
        return out
    out["applied"] = True
    return out


def _step_mlockall(lock_memory: bool) -> dict:
    if not lock_memory:
        return {"applied": False, "reason": "not requested"}
    if _c().mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        code = ctypes.get_errno()
        detail = ""
        if code in (errno.EPERM, errno.ENOMEM):
            detail = (f"RLIMIT_MEMLOCK is {_limit(resource.RLIMIT_MEMLOCK)} bytes "
                      "(systemd: LimitMEMLOCK=infinity) or CAP_IPC_LOCK")
        return {"applied": False, "reason": _reason(code, detail)}
    _saved["mlockall"] = True
    out = {"applied": True}
    kib = _vmlck_kib()
    if kib is not None:
        out["locked_kib"] = kib
    return out


def _step_timer_slack(ns) -> dict:
    if ns is None:
        return {"applied": False, "reason": "not requested"}
    out = {"applied": False, "ns": ns}
    if not isinstance(ns, int) or isinstance(ns, bool) or ns < 1:
        out["reason"] = _reason(errno.EINVAL, "timer slack must be an integer >= 1 ns")
        return out
    try:
        before = _get_slack()
        _set_slack(ns)
    except OSError as e:
        out["reason"] = _reason(e.errno)
        return out
    _saved.setdefault("timer_slack", before)
    now = _get_slack()
    out.update(applied=(now == ns), ns=now)
    if now != ns:
        out["reason"] = f"kernel kept {now} ns"
    return out


def _recheck_slack(report: dict) -> None:
    """Newer kernels give a SCHED_FIFO thread no timer slack at all (0 ns, and PR_SET_TIMERSLACK is
    ignored for it): report the slack in force after the policy change."""
    r = report["timer_slack"]
    if "ns" not in r or not report["sched_fifo"]["applied"]:
        return
    try:
        now = _get_slack()
    except OSError:
        return
    if now != r["ns"] and 0 <= now <= r["ns"]:
        r["ns"] = now
        r["applied"] = True
        r.pop("reason", None)
        r["note"] = "no slack under SCHED_FIFO"


def _step_gc(freeze: bool) -> dict:
    if not freeze:
        return {"applied": False, "reason": "not requested"}
    _saved.setdefault("gc", gc.isenabled())
    gc.collect()
    gc.freeze()
    gc.disable()
    return {"applied": True, "frozen_objects": gc.get_freeze_count(), "enabled": gc.isenabled()}


# ---------------------------------------------------------------------------------------- API

def apply_realtime(priority: int | None = 80, cpus: list[int] | None = None, lock_memory: bool = True,
                   timer_slack_ns: int | None = 1, gc_freeze: bool = True, require: bool = False,
                   *, reset_on_fork: bool = True) -> dict:
    """Make the calling thread real-time; see the module docstring for the rules. Outside the loop.

    Returns ``{step: {"applied": bool, ...}}`` for each of ``STEPS``; a step that did not apply has a
    ``"reason"`` ("not permitted (EPERM): ...", "invalid argument (EINVAL): ...", "not requested").
    ``priority=None``, ``cpus=None``, ``lock_memory=False``, ``timer_slack_ns=None`` and
    ``gc_freeze=False`` skip their step.
    With ``require=True``, a requested step that did not apply raises ``RealtimeError`` after all steps
    were tried; the steps that did apply stay applied (call ``restore()`` to undo them).
    """
    report: dict = dict.fromkeys(STEPS)
    # Order of execution: the slow, allocating steps first, SCHED_FIFO last, so that the collection
    # and the page faulting of mlockall do not run at real-time priority.
    report["gc"] = _step_gc(gc_freeze)
    report["mlockall"] = _step_mlockall(lock_memory)
    report["timer_slack"] = _step_timer_slack(timer_slack_ns)
    report["affinity"] = _step_affinity(cpus)
    report["sched_fifo"] = _step_sched_fifo(priority, reset_on_fork)
    _recheck_slack(report)
    if require:
        failed = [s for s in STEPS
                  if not report[s]["applied"] and report[s].get("reason") != "not requested"]
        if failed:
            raise RealtimeError(failed, report)
    return report


def describe(report: dict) -> list[str]:
    """One line per step for the start-up output, e.g. ``"SCHED_FIFO priority 80: applied"``."""
    lines = []
    for step in STEPS:
        r = report.get(step)
        if r is None:
            continue
        label = _label(report, step)
        if r["applied"]:
            extra = {"affinity": lambda: f" (CPUs {_cpu_list(r['cpus'])})",
                     "timer_slack": lambda: (f" ({r['ns']} ns, {r['note']})" if "note" in r
                                             else f" ({r['ns']} ns)"),
                     "mlockall": lambda: (f" ({r['locked_kib']} KiB locked)" if "locked_kib" in r
                                          else ""),
                     "gc": lambda: f" ({r['frozen_objects']} objects frozen, collector off)",
                     }.get(step, lambda: "")()
            lines.append(f"{label}: applied{extra}")
        else:
            lines.append(f"{label}: {r.get('reason', 'not applied')}")
    return lines


def restore() -> dict:
    """Undo what the last ``apply_realtime()`` of this process changed, in the calling thread.

    Returns ``{step: True}`` for each step put back. Going from SCHED_FIFO with SCHED_RESET_ON_FORK
    back to SCHED_OTHER needs no privilege.
    """
    done = {}
    if "sched_fifo" in _saved:
        policy, prio = _saved.pop("sched_fifo")
        policy &= ~os.SCHED_RESET_ON_FORK
        os.sched_setscheduler(0, policy, os.sched_param(prio))
        done["sched_fifo"] = True
    if "affinity" in _saved:
        os.sched_setaffinity(0, _saved.pop("affinity"))
        done["affinity"] = True
    if _saved.pop("mlockall", False):
        _c().munlockall()
        done["mlockall"] = True
    if "timer_slack" in _saved:
        _set_slack(_saved.pop("timer_slack"))
        done["timer_slack"] = True
    if "gc" in _saved:
        gc.unfreeze()
        if _saved.pop("gc"):
            gc.enable()
        done["gc"] = True
    return done


def reset_child_scheduling() -> dict:
    """For a child of the real-time process: go back to an ordinary process. Call it first thing.

    Sets SCHED_OTHER at nice 0 (already the case when the parent used SCHED_RESET_ON_FORK), the
    affinity to all online CPUs, the default 50 us timer slack, unlocks memory, and unfreezes and
    re-enables the gc. Each entry of the result is ``True`` or the error text; nothing raises.
    """
    out: dict = {}

    def attempt(step, fn):
        try:
            fn()
            out[step] = True
        except OSError as e:
            out[step] = _reason(e.errno or errno.EINVAL)

    attempt("sched_other", lambda: os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)))
    attempt("affinity", lambda: os.sched_setaffinity(0, _online_cpus()))
    attempt("timer_slack", lambda: _set_slack(DEFAULT_TIMER_SLACK_NS))
    _c().munlockall()
    out["munlockall"] = True
    gc.unfreeze()
    gc.enable()
    out["gc"] = True
    _saved.clear()  # a forked child's copy of the parent's undo state is not its own
    return out
