"""The compiled fused kernel (tdfh_rt/sim/ckernel.c) against the Python kernel it translates.

Equal bit for bit: every figure a run returns and every state it leaves in the objects (plant, bench,
servo, controller, the FFC's eta chain), the traces, on every disturbance case and controller, with
end stops, rotor lag, servo slew, phi_known, trim feed-forward, an FFC of order m = 2, a saturating
run, a diverging plant and an infinite gain. Then the build: the fallback to Python (forced, or no
compiler), a corrupted cache file rebuilt, two processes building at once, the kernel named in
``sim --json``, a bad ``TDFH_SIM_KERNEL`` refused with exit 2, and the daemon's path never importing
the module. Short runs: the whole module takes seconds.
"""
from __future__ import annotations

import copy
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tdfh_rt import config
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.control.disturbance import CASES, phi_case
from tdfh_rt.control.model import PlantParams
from tdfh_rt.control.reference import scenario_references
from tdfh_rt.controllers import make_controller
from tdfh_rt.sim import ckernel
from tdfh_rt.sim.batch import ControllerSpec
from tdfh_rt.sim import kernel as pykernel
from tdfh_rt.sim.plant import SimBench, bench_from_config
from tdfh_rt.sim.scalar import simulate

ROOT = Path(__file__).resolve().parent.parent
needs_cc = pytest.mark.skipif(ckernel.compiler() is None,
                              reason="no C compiler (cc, gcc or $CC): the C kernel cannot be built here")
ENV = {k: v for k, v in os.environ.items() if k not in (ckernel.ENV, "CC")}


def _scenario(scen):
    """The paper scenario shortened to 3.6 s with a move on each axis and a step: every branch of the
    reference (hold, move, step, hold after) within a short run."""
    return config.ScenarioConfig.model_validate({
        "name": "short-moves", "duration": 3.6, "theta0": scen.theta0, "psi0": scen.psi0,
        "theta": {"initial": -0.8, "moves": [{"t_i": 0.5, "t_f": 2.0, "to": 0.1},
                                              {"t_i": 3.0, "t_f": 3.0, "to": 0.15}]},
        "psi": {"initial": -0.3, "moves": [{"t_i": 1.0, "t_f": 3.4, "to": 0.4}]}})


def _state(obj, depth=0):
    """Every attribute of the objects a run touches, as exact text (repr keeps every bit, NaN too)."""
    if isinstance(obj, (float, int, bool, str)) or obj is None:
        return repr(obj)
    if isinstance(obj, (list, tuple)):
        return [_state(x, depth + 1) for x in obj]
    if isinstance(obj, (np.random.Generator, np.ndarray)) or depth > 3:
        return None
    names = set(getattr(obj, "__dict__", {}))
    for cls in type(obj).__mro__:
        names.update(getattr(cls, "__slots__", ()))
    return {n: _state(getattr(obj, n), depth + 1) for n in sorted(names) if hasattr(obj, n)
            and not callable(getattr(obj, n))}


def _objects(cfg, scen, ctrl, bench=None):
    c = copy.deepcopy(ctrl)
    c.reset()
    b = bench() if bench else bench_from_config(cfg, scen)
    th, ps = scenario_references(scen)
    return c, b, servo_from_config(cfg), th, ps


def _both(cfg, scen, ctrl, case, *, every=0, bench=None, n_ticks=None):
    """Run the Python kernel and the C kernel on fresh, equal objects; returns both outcomes (the
    returned figures, the trace, the objects' states afterwards) and the Python kernel's figures."""
    from tdfh_rt.sim.scalar import Trace
    n = n_ticks if n_ticks is not None else int(round(scen.duration / cfg.loop.period))
    lib = ckernel.choose("c")
    ctrl = ctrl.build(cfg) if isinstance(ctrl, ControllerSpec) else make_controller(ctrl, cfg)
    out, figures = [], None
    for run in (pykernel.run, lambda *a, **kw: ckernel.run(lib, *a, **kw)):
        objs = _objects(cfg, scen, ctrl, bench)
        assert pykernel.supported(objs[0], objs[1], objs[3], objs[4])
        assert ckernel.supported(objs[1], phi_case(case))
        tr = Trace(every) if every else None
        res = run(*objs, phi_case(case), n, cfg.saturation.u_min, cfg.saturation.u_max, trace=tr)
        out.append((repr(res), _state(tr), _state(objs[:3])))
        figures = figures or res
    return out[0], out[1], figures


@needs_cc
@pytest.mark.parametrize("overrides", [
    {},
    {"plant": {"stops": True}, "actuation": {"rotor_lag": 0.05}},
    {"ffc": {"phi_known": True}, "servo": {"slew": 2.0}, "lqr": {"gravity_ff": "trim"}},
    {"ffc": {"pitch": {"poles": config.PITCH_POLES + [[-3.0, 0.0]]}}},
], ids=["paper", "stops-lag", "phi-known-slew-trim", "ffc-m2"])
def test_c_kernel_equals_the_python_kernel_bit_for_bit(overrides):
    """Every case on the paper config, two (the step schedule and the chirp-like case 5) on the rest;
    case 5 with a trace."""
    cfg, scen = config.load(None, "paper", overrides)
    scen = _scenario(scen)
    saturated = 0
    for ctrl in ("ffc", "lqr-paper", "lqr"):
        for case in CASES if not overrides else (2, 5):
            py, c, res = _both(cfg, scen, ctrl, case, every=7 if case == 5 else 0)
            assert py == c, (ctrl, case)
            saturated += res[4]
    if overrides.get("ffc", {}).get("pitch"):
        assert len(make_controller("ffc", cfg).pitch.eta) == 3       # the m = 2 chain really ran
    assert saturated > 0                                           # the saturation count is exercised


@needs_cc
def test_a_diverging_plant_and_an_infinite_gain_end_the_same_way():
    """Negative yaw friction (psi past 1e6 within seconds) and an infinite gain (a NaN command):
    both kernels stop at the same tick with the same figures and states."""
    cfg, scen = config.load(None, "paper")
    bad = lambda: SimBench(PlantParams(B_psi=-8.0), cfg.loop.period, scen.theta0, scen.psi0,  # noqa: E731
                           stops=False)
    py, c, res = _both(cfg, scen, "ffc", 3, bench=bad, n_ticks=20000, every=50)
    assert py == c
    assert res[6] is True and res[5] < 19999        # it did diverge, early
    K = [list(row) for row in make_controller("lqr-paper", cfg).K]
    K[0][0] = math.inf
    spec = ControllerSpec("lqr", K=tuple(map(tuple, K)))
    py, c, res = _both(cfg, _scenario(scen), spec, 1, n_ticks=500)
    assert py == c and res[6] is True and res[5] < 499


@needs_cc
def test_simulate_runs_the_c_kernel_on_the_ideal_bench_and_python_elsewhere(monkeypatch):
    cfg, scen = config.load(None, "paper")
    a = simulate(cfg, scen, 2, "lqr", duration=2.0)
    monkeypatch.setenv(ckernel.ENV, "python")
    b = simulate(cfg, scen, 2, "lqr", duration=2.0)
    assert (a.pop("kernel"), b.pop("kernel")) == ("c", "python")
    a.pop("wall_seconds"), b.pop("wall_seconds")
    assert a == b
    monkeypatch.delenv(ckernel.ENV)
    real, _ = config.load(None, "paper", {"actuation": dict(config.REALISTIC)})
    assert simulate(real, scen, 2, "lqr", duration=0.5)["kernel"] == "python"   # noise: not in C
    avg, _ = config.load(None, "paper", {"lqr": {"output_average": 5}})
    assert simulate(avg, scen, 2, "lqr", duration=0.5, kernel="c")["kernel"] == "loop"


def _py(code, env, **kw):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=120, **kw)


PROBE = ("from tdfh_rt import config; from tdfh_rt.sim.scalar import simulate; from tdfh_rt.sim import "
         "ckernel; cfg, s = config.load(None, 'paper'); r = simulate(cfg, s, 5, 'ffc', duration=1.0); "
         "print(r['kernel'], repr(r['ise_theta']), ckernel.status())")


def _kernel_files(folder) -> list[str]:
    """The kernel builds and their digests in the cache folder (the FFC designs of runs, which share
    it, are not the kernel's: tdfh_rt.controllers.axis_design), temporary files included."""
    return sorted(p.name for p in folder.iterdir() if "ckernel" in p.name) if folder.exists() else []


@needs_cc
def test_the_table_says_why_a_run_was_not_the_c_kernels(tmp_path):
    """The table's last line names each kernel but C with its reason: a realistic bench (the C
    kernel has the ideal one), TDFH_SIM_KERNEL=python, and --log (the daemon's lockstep loop)."""
    env = dict(ENV, XDG_CACHE_HOME=str(tmp_path / "cache"))
    for extra, kenv, tail in (
            (["--actuation", "realistic"], {}, "kernel python (the C kernel covers the ideal bench only)"),
            ([], {ckernel.ENV: "python"}, "kernel python (TDFH_SIM_KERNEL=python)"),
            (["--log", str(tmp_path / "logs")], {}, "kernel loop (--log: the daemon's lockstep loop)"),
            ([], {}, "kernel c")):
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", "sim", "--duration", "1", "--no-progress", *extra],
                           capture_output=True, text=True, env=dict(env, **kenv), cwd=tmp_path, timeout=120)
        assert r.returncode == 0 and r.stdout.rstrip().endswith(tail), (extra, r.stdout, r.stderr)


def test_without_a_compiler_the_python_kernel_runs_and_says_why(tmp_path):
    env = dict(ENV, XDG_CACHE_HOME=str(tmp_path), CC="no-such-compiler-here")
    r = _py(PROBE, env)
    assert r.returncode == 0, r.stderr
    kernel, ise, status = r.stdout.split(" ", 2)
    assert kernel == "python" and status.strip() == "python: no C compiler found (cc, gcc or $CC)"
    cfg, scen = config.load(None, "paper")
    assert float(ise) == simulate(cfg, scen, 5, "ffc", duration=1.0, kernel="python")["ise_theta"]
    assert _kernel_files(tmp_path / "tdfh-rt") == []       # no kernel built
    # asked for C: refused with the reason, exit 2, no traceback
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "sim", "--duration", "1"], capture_output=True,
                       text=True, env=dict(env, TDFH_SIM_KERNEL="c"), cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("tdfh-rt: error: TDFH_SIM_KERNEL: the C kernel was asked for: "
                                "no C compiler found (cc, gcc or $CC)")
    # the table says which kernel ran, and why not C
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "sim", "--duration", "1"], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and r.stdout.rstrip().endswith(
        "kernel python (no C compiler found (cc, gcc or $CC))"), r.stdout


def test_a_failed_build_falls_back_and_leaves_no_file(tmp_path):
    """A compiler that fails (here ``false``): the Python kernel runs, the reason names the compiler,
    and the cache holds no half-built file."""
    false = shutil.which("false")
    env = dict(ENV, XDG_CACHE_HOME=str(tmp_path), CC=false)
    r = _py(PROBE, env)
    assert r.returncode == 0, r.stderr
    kernel, _, status = r.stdout.split(" ", 2)
    assert kernel == "python" and status.startswith(f"python: the C kernel could not be built: {false} "
                                                    "failed (1)"), status
    assert _kernel_files(tmp_path / "tdfh-rt") == []


def test_a_kernel_name_that_is_not_one_is_refused(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "sim", "--duration", "1"], capture_output=True,
                       text=True, env=dict(ENV, TDFH_SIM_KERNEL="numba", XDG_CACHE_HOME=str(tmp_path)),
                       cwd=ROOT, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == ("tdfh-rt: error: TDFH_SIM_KERNEL: 'numba' (allowed: python or c, or "
                                "unset for c when a compiler is found)")


@needs_cc
def test_a_corrupted_cache_file_is_rebuilt_and_json_names_the_kernel(tmp_path):
    env = dict(ENV, XDG_CACHE_HOME=str(tmp_path))
    r = _py(PROBE, env)
    assert r.returncode == 0 and r.stdout.split()[0] == "c", r.stdout + r.stderr
    built = list((tmp_path / "tdfh-rt").glob("ckernel-*.so"))
    assert len(built) == 1 and built[0].name == ckernel.library_path(ckernel.compiler()).name
    good = built[0].read_bytes()
    built[0].write_bytes(good[: len(good) // 3])         # a half-written or damaged file
    r2 = _py(PROBE, env)
    assert r2.returncode == 0 and r2.stdout == r.stdout, r2.stderr
    assert ckernel._whole(built[0]) and len(built[0].read_bytes()) > len(good) // 3   # rebuilt
    assert _kernel_files(tmp_path / "tdfh-rt") == [
        built[0].with_suffix(".sha256").name, built[0].name]                      # no temp left
    for forced, want in (("", "c"), ("python", "python")):
        e = dict(env, TDFH_SIM_KERNEL=forced) if forced else env
        out = subprocess.run([sys.executable, "-m", "tdfh_rt", "sim", "--duration", "1", "--json"],
                             capture_output=True, text=True, env=e, cwd=ROOT, timeout=120)
        assert out.returncode == 0, out.stderr
        assert [x["kernel"] for x in json.loads(out.stdout)["runs"]] == [want]


@needs_cc
def test_old_builds_do_not_pile_up_in_the_cache(tmp_path):
    """A build removes the kernels beyond the four used last (their digests with them); a load
    counts as a use."""
    folder = tmp_path / "tdfh-rt"
    folder.mkdir()
    old = []
    for i in range(6):
        so = folder / f"ckernel-{i:020d}.so"
        so.write_bytes(b"an old build")
        so.with_suffix(".sha256").write_text("0\n")
        os.utime(so, (1000.0 + i, 1000.0 + i))
        old.append(so)
    env = dict(ENV, XDG_CACHE_HOME=str(tmp_path))
    r = _py(PROBE, env)
    assert r.returncode == 0 and r.stdout.startswith("c "), r.stdout + r.stderr
    lib = folder / ckernel.library_path(ckernel.compiler()).name
    kept = [lib] + old[-3:]                      # the new build and the three used last
    assert _kernel_files(folder) == sorted(
        [p.name for p in kept] + [p.with_suffix(".sha256").name for p in kept])
    os.utime(lib, (500.0, 500.0))
    r = _py(PROBE, env)                          # a load (no build) marks it used again
    assert r.returncode == 0 and lib.stat().st_mtime > 10_000


@needs_cc
def test_two_processes_building_at_once_both_load_a_whole_file(tmp_path):
    env = dict(ENV, XDG_CACHE_HOME=str(tmp_path))
    procs = [subprocess.Popen([sys.executable, "-c", PROBE], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT) for _ in range(2)]
    try:
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], outs
    assert outs[0][0] == outs[1][0] and outs[0][0].startswith("c ")
    lib = ckernel.library_path(ckernel.compiler())
    assert _kernel_files(tmp_path / "tdfh-rt") == [
        lib.with_suffix(".sha256").name, lib.name]


def test_the_daemons_path_never_imports_the_c_kernel():
    """``tdfh-rt run`` and the 1 kHz loop: the compiled kernel is offline only."""
    code = ("import sys, tdfh_rt.daemon, tdfh_rt.cli.run, tdfh_rt.rt.loop, tdfh_rt.backends.sim; "
            "print(sorted(m for m in sys.modules if m.startswith('tdfh_rt.sim.')))")
    r = _py(code, ENV)
    assert r.returncode == 0, r.stderr
    loaded = eval(r.stdout)
    assert "tdfh_rt.sim.plant" in loaded      # the check sees the sim modules the daemon does load
    assert "tdfh_rt.sim.ckernel" not in loaded and "tdfh_rt.sim.kernel" not in loaded, loaded


def _numpy_trig_is_libm() -> bool:
    x = np.linspace(-4.0, 4.0, 20001)
    return all(float(a) == math.sin(float(t)) and float(b) == math.cos(float(t))
               for a, b, t in zip(np.sin(x), np.cos(x), x))


@needs_cc
@pytest.mark.parametrize("overrides", [
    {"actuation": dict(config.REALISTIC), "plant": {"stops": True},
     "ffc": {"output_average": 20}, "lqr": {"output_average": 20}},
    {"actuation": dict(config.REALISTIC, counts_per_rev=0, esc_hold=False)},
    {"ffc": {"phi_known": True}, "servo": {"slew": 2.0}, "lqr": {"gravity_ff": "trim"}},
], ids=["realistic-stops-average", "noise-delay-lag", "phi-known-slew-trim"])
def test_the_batched_path_in_c_equals_numpy_bit_for_bit(overrides):
    """``simulate_batch`` (tune, study) runs each run's tick in C: every figure (ISE measured and
    true, effort, chatter, saturation, tail metrics, final state) equals the numpy batch's as exact
    text, with the realistic set, the output average, phi scales and seeds, over a chunk end."""
    if not _numpy_trig_is_libm():
        pytest.skip("numpy's sin/cos differ from the C library's on this machine: the two batched "
                    "paths then agree to rounding only (docs/simulation.md)")
    from tdfh_rt.sim.batch import RunSpec, simulate_batch
    cfg, scen = config.load(None, "paper", overrides)
    runs = [RunSpec(c, case=k, seed=k, phi_scale=1.5 if k == 4 else 1.0)
            for c in ("ffc", "lqr") for k in (2, 4, 5)]
    c = simulate_batch(cfg, scen, runs, duration=1.25, tail=0.3, kernel="c")
    py = simulate_batch(cfg, scen, runs, duration=1.25, tail=0.3, kernel="python")
    for a, b in zip(c, py):
        a.pop("wall_seconds"), b.pop("wall_seconds")
        assert repr(a) == repr(b), (a["controller"], a["case"])
    assert any(r["saturated_fraction"] > 0 for r in c) or overrides.get("servo")
    assert simulate_batch(cfg, scen, runs[:1], duration=0.2, kernel="auto")[0]["ticks"] == 200


@needs_cc
def test_a_diverging_batched_run_ends_as_in_numpy():
    """Negative yaw friction: flagged at the same chunk end, parked, its figures as numpy's."""
    from tdfh_rt.sim.batch import RunSpec, simulate_batch
    cfg, scen = config.load(None, "paper", {"actuation": dict(config.REALISTIC)})
    bad = PlantParams(B_psi=-8.0)
    runs = [RunSpec("ffc", case=1, plant=bad, seed=1), RunSpec("lqr", case=3, plant=bad)]
    c = simulate_batch(cfg, scen, runs, duration=4.0, kernel="c")
    py = simulate_batch(cfg, scen, runs, duration=4.0, kernel="python")
    for a, b in zip(c, py):
        a.pop("wall_seconds"), b.pop("wall_seconds")
        assert a["diverged"] and a["final_psi"] is None and a["ticks"] < 4000
        assert repr(a) == repr(b)
