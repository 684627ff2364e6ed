"""Real-time setup (tdfh_rt.rt.rtsetup). Every apply_realtime() runs in a subprocess, so the test runner
itself never becomes real-time, never locks its memory and keeps its gc."""

import json
import os
import resource
import subprocess
import sys
import textwrap

import pytest

from tdfh_rt.rt import rtsetup

IS_ROOT = os.geteuid() == 0
NOBODY = 65534
root_only = pytest.mark.skipif(not IS_ROOT, reason="needs root (CI runs as root): SCHED_FIFO, "
                               "mlockall and dropping to another user")

PRELUDE = """
import gc, json, os, resource, sys
from tdfh_rt.rt import rtsetup

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return line.split(":", 1)[1].strip()

def observe():
    return {"policy": os.sched_getscheduler(0), "priority": os.sched_getparam(0).sched_priority,
            "affinity": sorted(os.sched_getaffinity(0)), "vmlck_kib": int(status("VmLck").split()[0]),
            "slack": rtsetup._get_slack(), "gc_enabled": gc.isenabled(),
            "frozen": gc.get_freeze_count()}

def child_policy_after(fn):
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            extra = fn() if fn else None
            os.write(w, json.dumps({"observed": observe(), "extra": extra}).encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.waitpid(pid, 0)
    return json.loads(data)

out = {}
"""


def run(body: str) -> dict:
    """Run PRELUDE + body in a fresh interpreter; the body fills ``out``, printed as JSON."""
    code = PRELUDE + textwrap.dedent(body) + "\nprint(json.dumps(out))\n"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_the_test_runner_itself_is_not_realtime():
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert rtsetup._saved == {}


@root_only
def test_apply_realtime_applies_every_step_and_reports_it():
    cpu = max(os.sched_getaffinity(0))
    out = run(f"""
        out["before"] = observe()
        out["report"] = rtsetup.apply_realtime(priority=10, cpus=[{cpu}])
        out["after"] = observe()
        out["lines"] = rtsetup.describe(out["report"])
    """)
    rep, after, before = out["report"], out["after"], out["before"]
    assert list(rep) == list(rtsetup.STEPS)
    assert all(rep[s]["applied"] for s in rtsetup.STEPS), rep
    assert rep["sched_fifo"] == {"applied": True, "priority": 10, "reset_on_fork": True}
    assert rep["affinity"] == {"applied": True, "cpus": [cpu]}
    # 1 ns as asked, or 0 ns on kernels that give SCHED_FIFO threads no slack at all
    assert rep["timer_slack"]["applied"] is True and rep["timer_slack"]["ns"] in (0, 1)
    assert rep["gc"]["enabled"] is False and rep["gc"]["frozen_objects"] > 1000
    # what the kernel and the interpreter now say
    assert before["policy"] == os.SCHED_OTHER and before["vmlck_kib"] == 0
    assert after["policy"] == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    assert after["priority"] == 10
    assert after["affinity"] == [cpu]
    assert after["vmlck_kib"] > 1000 and rep["mlockall"]["locked_kib"] > 1000
    assert after["slack"] == rep["timer_slack"]["ns"]
    # frozen objects that die later leave the permanent generation: the count can only shrink
    assert after["gc_enabled"] is False and 1000 < after["frozen"] <= rep["gc"]["frozen_objects"]
    assert out["lines"] == [
        "SCHED_FIFO priority 10: applied",
        f"CPU affinity: applied (CPUs {cpu})",
        f"mlockall: applied ({rep['mlockall']['locked_kib']} KiB locked)",
        "timer slack: applied (1 ns)" if rep["timer_slack"]["ns"] == 1 else
        "timer slack: applied (0 ns, no slack under SCHED_FIFO)",
        f"gc freeze: applied ({rep['gc']['frozen_objects']} objects frozen, collector off)",
    ]


@root_only
def test_children_are_never_realtime():
    out = run("""
        rtsetup.apply_realtime(priority=10, cpus=[0])
        out["plain"] = child_policy_after(None)["observed"]
        out["reset"] = child_policy_after(rtsetup.reset_child_scheduling)
        import subprocess
        out["exec"] = int(subprocess.run([sys.executable, "-c",
                              "import os; print(os.sched_getscheduler(0))"],
                             capture_output=True, text=True).stdout)
    """)
    # SCHED_RESET_ON_FORK: a forked child, and a program it executes, start as SCHED_OTHER
    assert out["plain"]["policy"] == os.SCHED_OTHER and out["plain"]["priority"] == 0
    assert out["exec"] == os.SCHED_OTHER
    assert out["plain"]["vmlck_kib"] == 0  # memory locks are not inherited
    # what a forked child does inherit, and what reset_child_scheduling() puts back
    assert out["plain"]["affinity"] == [0] and out["plain"]["slack"] <= 1
    assert out["plain"]["gc_enabled"] is False
    reset = out["reset"]
    assert all(v is True for v in reset["extra"].values()), reset["extra"]
    obs = reset["observed"]
    assert obs["policy"] == os.SCHED_OTHER
    assert obs["affinity"] == sorted(rtsetup._online_cpus())
    assert obs["slack"] == rtsetup.DEFAULT_TIMER_SLACK_NS
    assert obs["gc_enabled"] is True and obs["frozen"] == 0


@root_only
def test_restore_undoes_every_step():
    out = run("""
        out["before"] = observe()
        rtsetup.apply_realtime(priority=10, cpus=[0])
        out["during"] = observe()
        out["done"] = rtsetup.restore()
        out["after"] = observe()
        out["again"] = rtsetup.restore()
    """)
    assert out["during"]["policy"] != out["before"]["policy"]
    assert out["done"] == dict.fromkeys(rtsetup.STEPS, True)
    after, before = out["after"], out["before"]
    for key in ("policy", "priority", "affinity", "vmlck_kib", "slack", "gc_enabled", "frozen"):
        assert after[key] == before[key], key
    assert out["again"] == {}


def test_invalid_arguments_are_reported_and_the_rest_still_applies():
    out = run("""
        out["report"] = rtsetup.apply_realtime(priority=0, cpus=[9999], lock_memory=False,
                                               timer_slack_ns=None)
        out["observed"] = observe()
        out["lines"] = rtsetup.describe(out["report"])
    """)
    rep = out["report"]
    assert rep["sched_fifo"]["applied"] is False
    assert rep["sched_fifo"]["reason"].startswith("invalid argument (EINVAL)")
    assert "1-99" in rep["sched_fifo"]["reason"]
    assert rep["affinity"] == {"applied": False, "cpus": [9999], "reason": rep["affinity"]["reason"]}
    assert "9999" in rep["affinity"]["reason"] and "EINVAL" in rep["affinity"]["reason"]
    assert rep["mlockall"] == {"applied": False, "reason": "not requested"}
    assert rep["timer_slack"] == {"applied": False, "reason": "not requested"}
    assert rep["gc"]["applied"] is True
    assert out["observed"]["policy"] == os.SCHED_OTHER
    assert out["lines"][0] == ("SCHED_FIFO priority 0: invalid argument (EINVAL): priority must be "
                               "an integer 1-99")
    assert out["lines"][2:4] == ["mlockall: not requested", "timer slack: not requested"]


def test_require_raises_a_realtime_error_naming_the_failed_steps():
    out = run("""
        try:
            rtsetup.apply_realtime(priority=0, cpus=[9999], require=True)
            out["raised"] = None
        except rtsetup.RealtimeError as e:
            out["raised"] = str(e)
            out["steps"] = e.steps
            out["report_keys"] = list(e.report)
        # a step that was not asked for is not a failure
        try:
            rtsetup.apply_realtime(priority=50, cpus=None, lock_memory=False, timer_slack_ns=None,
                                   gc_freeze=False, require=True)
            out["not_requested_raised"] = False
        except rtsetup.RealtimeError as e:
            out["not_requested_raised"] = e.steps
    """)
    assert out["raised"] is not None
    assert out["steps"] == ["sched_fifo", "affinity"]
    assert out["raised"].startswith("real-time setup required but failed: ")
    assert "SCHED_FIFO priority 0: invalid argument (EINVAL)" in out["raised"]
    assert "CPU affinity: invalid argument (EINVAL): CPUs 9999 not available" in out["raised"]
    assert "mlockall" not in out["raised"]  # it applied
    assert out["report_keys"] == list(rtsetup.STEPS)
    if IS_ROOT:
        assert out["not_requested_raised"] is False


@root_only
def test_an_unprivileged_process_gets_not_permitted_without_the_limits():
    """Drop to nobody with RLIMIT_RTPRIO = 0 and RLIMIT_MEMLOCK = 0: what a user without the unit's
    LimitRTPRIO= and LimitMEMLOCK= sees. The unprivileged steps still apply."""
    out = run(f"""
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        os.setgid({NOBODY}); os.setuid({NOBODY})
        out["report"] = rtsetup.apply_realtime(priority=80, cpus=[0])
        out["lines"] = rtsetup.describe(out["report"])
        out["observed"] = observe()
        try:
            rtsetup.apply_realtime(priority=80, require=True)
        except rtsetup.RealtimeError as e:
            out["error"] = str(e); out["steps"] = e.steps
    """)
    rep = out["report"]
    assert rep["sched_fifo"]["applied"] is False
    assert rep["sched_fifo"]["reason"] == ("not permitted (EPERM): RLIMIT_RTPRIO is 0, need >= 80 "
                                           "(systemd: LimitRTPRIO=) or CAP_SYS_NICE")
    assert rep["mlockall"]["applied"] is False
    assert rep["mlockall"]["reason"].startswith("not permitted (EPERM): RLIMIT_MEMLOCK is 0 bytes")
    assert rep["affinity"]["applied"] and rep["timer_slack"]["applied"] and rep["gc"]["applied"]
    assert out["observed"]["policy"] == os.SCHED_OTHER and out["observed"]["vmlck_kib"] == 0
    assert out["lines"][0].startswith("SCHED_FIFO priority 80: not permitted (EPERM)")
    assert out["steps"] == ["sched_fifo", "mlockall"]
    assert "SCHED_FIFO priority 80: not permitted (EPERM)" in out["error"]


@root_only
def test_a_small_memlock_limit_reports_enomem():
    out = run(f"""
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 * 1024, 64 * 1024))
        os.setgid({NOBODY}); os.setuid({NOBODY})
        out["report"] = rtsetup.apply_realtime(priority=80, cpus=None)
    """)
    assert out["report"]["mlockall"]["reason"].startswith(
        "not permitted (ENOMEM): RLIMIT_MEMLOCK is 65536 bytes (systemd: LimitMEMLOCK=infinity)")


@root_only
def test_the_unit_limits_suffice_without_capabilities():
    """What the unit grants (LimitRTPRIO=95, LimitMEMLOCK=infinity) to a user without capabilities
    is enough for SCHED_FIFO and mlockall. Raising a hard limit needs CAP_SYS_RESOURCE, which a
    container may lack: then this cannot be shown here."""
    soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    mem_hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)[1]
    if hard < 95 or mem_hard != resource.RLIM_INFINITY:
        probe = subprocess.run([sys.executable, "-c",
                                "import resource as r; r.setrlimit(r.RLIMIT_RTPRIO, (95, 95)); "
                                "r.setrlimit(r.RLIMIT_MEMLOCK, (r.RLIM_INFINITY,) * 2)"],
                               capture_output=True, text=True)
        if probe.returncode != 0:
            pytest.skip("cannot raise RLIMIT_RTPRIO / RLIMIT_MEMLOCK here (no CAP_SYS_RESOURCE, "
                        f"hard limits {hard} / {mem_hard})")
    out = run(f"""
        resource.setrlimit(resource.RLIMIT_RTPRIO, (95, 95))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (resource.RLIM_INFINITY,) * 2)
        os.setgid({NOBODY}); os.setuid({NOBODY})
        out["caps"] = status("CapEff")
        out["report"] = rtsetup.apply_realtime(priority=80, cpus=None)
        out["observed"] = observe()
    """)
    assert int(out["caps"], 16) == 0
    assert out["report"]["sched_fifo"]["applied"], out["report"]
    assert out["report"]["mlockall"]["applied"], out["report"]
    assert out["observed"]["policy"] == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK


def test_every_step_can_be_left_out():
    out = run("""
        out["report"] = rtsetup.apply_realtime(priority=None, cpus=None, lock_memory=False,
                                               timer_slack_ns=None, gc_freeze=False, require=True)
        out["lines"] = rtsetup.describe(out["report"])
        out["observed"] = observe()
        out["restored"] = rtsetup.restore()
    """)
    assert all(r["applied"] is False and r["reason"] == "not requested"
               for r in out["report"].values())
    assert out["lines"] == ["SCHED_FIFO: not requested", "CPU affinity: not requested",
                            "mlockall: not requested", "timer slack: not requested",
                            "gc freeze: not requested"]
    assert out["observed"]["policy"] == os.SCHED_OTHER and out["observed"]["gc_enabled"] is True
    assert out["restored"] == {}


def test_report_is_json_and_describe_covers_every_step():
    out = run("""
        out["report"] = rtsetup.apply_realtime(priority=0, cpus=None, lock_memory=False)
    """)
    rep = out["report"]
    assert json.loads(json.dumps(rep)) == rep
    lines = rtsetup.describe(rep)
    assert len(lines) == len(rtsetup.STEPS)
    assert lines[1] == "CPU affinity: not requested"


def test_cpu_list_formatting():
    assert rtsetup._cpu_list([0, 1, 2, 5, 7, 8]) == "0-2,5,7-8"
    assert rtsetup._cpu_list([3]) == "3"

