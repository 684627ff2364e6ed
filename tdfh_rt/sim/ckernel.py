"""The fused kernel compiled: ``ckernel.c`` built on first use with the system C compiler, loaded with
``ctypes``: ``run`` is equal bit for bit to ``tdfh_rt.sim.kernel`` on the ideal bench (FFC and LQR,
with a trace), ``batch_run`` to one run of ``tdfh_rt.sim.batch``'s numpy tick.

Build: ``$CC`` (else ``cc``, else ``gcc``) with ``FLAGS`` into the per-user cache
(``fileio.cache_dir()``), named by a hash of the source, the compiler and the flags; compiled
into a temporary file of that folder and renamed into place, so two processes building at once never load a half-written file; its SHA-256 is written beside it and a
file that does not match (truncated or damaged: mapping one can crash the process), does not load
or has another layout is rebuilt. The cache keeps the ``KEEP_BUILDS`` kernels used last (older ones
are removed after a build). No compiler or a failed build: the Python kernel runs
and ``status()`` says why. ``TDFH_SIM_KERNEL=python|c`` forces one (``c`` then fails with the
reason instead of falling back). Why ctypes and not numba: the standard library, no new dependency.

Offline only: a real-time ``tdfh-rt run`` (the 1 kHz daemon) never imports this module
(tests/test_ckernel.py, tests/test_burst.py); ``run --lockstep`` loads it before its loop starts, for
its compiled tick (``tdfh_burst``, driven by ``tdfh_rt.sim.burst``).
Lifecycle side throughout: ``run`` packs the objects' state, calls the C loop once, and unpacks.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from tdfh_rt.control import disturbance
from tdfh_rt.control.ffc import FFC
from tdfh_rt.fileio import cache_dir
from tdfh_rt.errors import SetupError

SOURCE = Path(__file__).with_name("ckernel.c")
FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-builtin-sin", "-fno-builtin-cos",
         "-std=c99", "-Wall", "-Wextra")
LIBS = ("-lm",)
ABI = 2
ENV = "TDFH_SIM_KERNEL"
CHOICES = ("python", "c")
# ckernel.c's P_* and S_* layouts
N_PARAMS = 60
N_STATE = 21
N_BATCH = 18        # Q_* of the batch's tick
F_STOPS, F_FFC, F_PHI_KNOWN, F_FF_MEASURED = 1, 2, 4, 8
_CASES = {fn: case for case, fn in disturbance._TABLE.items()}
_CASE2 = [x for step in disturbance.CASE2_STEPS for x in step]

_lib = None
_status: str | None = None     # None: not tried yet; "c" or "python: <why>"

_D = ctypes.POINTER(ctypes.c_double)
_L = ctypes.POINTER(ctypes.c_long)


class KernelError(SetupError):
    """The C kernel was asked for (``TDFH_SIM_KERNEL=c``) and cannot be built or loaded."""

    where = ENV


def compiler() -> str | None:
    """The C compiler's path: ``$CC`` if set (else ``cc``, else ``gcc``), or None. Lifecycle side."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("cc") or shutil.which("gcc")


def library_path(cc: str) -> Path:
    """Where the kernel built by ``cc`` from this source with these flags lives. Lifecycle side."""
    h = hashlib.sha256(SOURCE.read_bytes())
    h.update("\0".join((cc, *FLAGS, *LIBS)).encode())
    return cache_dir() / f"ckernel-{h.hexdigest()[:20]}.so"


def _digest_path(target: Path) -> Path:
    return target.with_suffix(".sha256")


def _whole(target: Path) -> bool:
    """True when ``target`` is the very file its build wrote: its SHA-256 matches the digest written
    beside it (a truncated or damaged shared object can crash the process that maps it)."""
    try:
        want = _digest_path(target).read_text().strip()
        return hashlib.sha256(target.read_bytes()).hexdigest() == want
    except OSError:
        return False


def _replace_with(target: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``target`` and rename it into place (atomic)."""
    fd, tmp = tempfile.mkstemp(prefix=".ckernel-", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _build(cc: str, target: Path) -> None:
    """Compile into a temporary file beside ``target``, rename it into place (atomic), then write its
    digest the same way: a reader loads only a file whose digest matches."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".ckernel-", suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        r = subprocess.run([cc, *FLAGS, "-o", tmp, str(SOURCE), *LIBS], capture_output=True, text=True,
                           timeout=120)
        if r.returncode != 0:
            err = r.stderr.strip()[-600:]
            raise OSError(f"{cc} failed ({r.returncode})" + (f": {err}" if err else ""))
        if r.stderr.strip():
            raise OSError(f"{cc} warned (the kernel builds without warnings): {r.stderr.strip()[-600:]}")
        digest = hashlib.sha256(Path(tmp).read_bytes()).hexdigest()
        os.replace(tmp, target)
        _replace_with(_digest_path(target), (digest + "\n").encode())
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    _prune(target.parent)


#: built kernels kept in the cache: the newest by last use (each load touches its file), so the
#: builds of a few checkouts or versions in use stay and older ones do not pile up
KEEP_BUILDS = 4


def _prune(folder: Path) -> None:
    """Remove the kernels beyond the ``KEEP_BUILDS`` most recently used, with their digests. A
    process that still maps a removed file keeps its mapping; one about to load it rebuilds."""
    builds = []
    for so in folder.glob("ckernel-*.so"):
        try:
            builds.append((so.stat().st_mtime, so))
        except OSError:
            pass
    for _, so in sorted(builds, reverse=True)[KEEP_BUILDS:]:
        for f in (so, _digest_path(so)):
            try:
                f.unlink()
            except OSError:
                pass


def _open(path: Path):
    lib = ctypes.CDLL(str(path))
    if lib.tdfh_abi() != ABI or lib.tdfh_nparams() != N_PARAMS or lib.tdfh_nstate() != N_STATE:
        raise OSError(f"{path}: built for another layout")
    if lib.tdfh_batch_nq() != N_BATCH:
        raise OSError(f"{path}: built for another layout")
    b = lib.tdfh_batch_run
    b.restype = ctypes.c_int
    b.argtypes = [_D, _D, ctypes.c_int, ctypes.c_long, _D, _D, _D, _D, _D, _D, _D, _D, _D,
                  ctypes.c_long, _D]
    f = lib.tdfh_run
    f.restype = ctypes.c_int
    f.argtypes = [_D, _D, _D, _D, ctypes.c_long, ctypes.c_long, _D, _D,
                  _D, _D, ctypes.c_long, _D, _D, ctypes.c_long,
                  ctypes.c_int, _D, ctypes.c_long,
                  ctypes.c_long, ctypes.c_int, _D, _L, _D, ctypes.c_long, ctypes.c_long]
    g = lib.tdfh_burst
    g.restype = ctypes.c_long
    g.argtypes = [_D, _D, _D, _L, _D, _D, ctypes.c_long, ctypes.c_long, _D, _D,
                  _D, _D, ctypes.c_long, _D, _D, ctypes.c_long,
                  ctypes.c_int, _D, ctypes.c_long, ctypes.c_int,
                  ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.POINTER(ctypes.c_longlong),
                  ctypes.c_long]
    lib.tdfh_record_format.restype = ctypes.c_char_p
    lib.tdfh_burst_sizes.restype = ctypes.c_int
    lib.tdfh_burst_sizes.argtypes = [_L]
    return lib


def _load():
    """Build if needed and load; returns (lib, None) or (None, reason)."""
    cc = compiler()
    if cc is None:
        return None, "no C compiler found (cc, gcc or $CC)"
    try:
        path = library_path(cc)
        if _whole(path):
            try:
                lib = _open(path)
                os.utime(path)                   # its last use, for _prune
                return lib, None
            except (OSError, AttributeError):
                pass                             # stale: build it again
        _build(cc, path)
        return _open(path), None
    except (OSError, AttributeError, subprocess.SubprocessError) as e:
        return None, f"the C kernel could not be built: {e}"


def load():
    """The loaded library, or None when the Python kernel runs (``status()`` says why); builds on
    first use, once per process. Lifecycle side."""
    global _lib, _status
    if _status is None:
        lib, why = _load()
        _lib = lib
        _status = "c" if lib is not None else f"python: {why}"
    return _lib


def status() -> str:
    """``c``, or ``python: <reason>`` after ``load``. Lifecycle side."""
    load()
    return _status or ""


def wanted() -> str | None:
    """The kernel ``TDFH_SIM_KERNEL`` forces (``python`` or ``c``), or None. Lifecycle side."""
    v = os.environ.get(ENV, "").strip().lower()
    if not v:
        return None
    if v not in CHOICES:
        raise KernelError(f"'{os.environ[ENV]}' (allowed: python or c, or unset for c when a "
                          "compiler is found)")
    return v


def choose(want: str | None = None):
    """The library to run, or None for the Python kernel: ``want`` (``python`` or ``c``) if given,
    else as ``TDFH_SIM_KERNEL`` says, else C when it builds; a ``c`` asked for that cannot be had
    raises ``KernelError``. Lifecycle side."""
    w = want or wanted()
    if w == "python":
        return None
    lib = load()
    if lib is None and w == "c":
        raise KernelError(f"the C kernel was asked for: {_status.split(': ', 1)[1]}")
    return lib


def supported(bench, phi_of) -> bool:
    """True when ``run`` covers a run that ``kernel.supported`` accepts: the ideal bench and one of
    the five disturbance cases. Lifecycle side."""
    if bench.quantize or bench.noise > 0.0 or bench.delay or bench.esc_hold:
        return False
    return phi_of in _CASES


def params(T, plant, beta, s_min, s_max, s_step, ctrl, lo, hi) -> list:
    """ckernel.c's parameter array (P_*): the period, a ``model.Plant``'s constants and stops, the
    rotor lag, the servo, the controller's gains and clamp, the saturation count's bounds."""
    p = [0.0] * N_PARAMS
    p[0:23] = [T, 0.5 * T, T / 6.0, plant._mL2, plant._d11, plant._mgL, plant._Bt, plant._Bp,
               plant._Jp, plant._ktt, plant._kpt, plant._kpp, plant._ktp, plant.th_min,
               plant.th_max, beta, s_min, s_max, s_step, ctrl.u_min, ctrl.u_max, lo, hi]
    if type(ctrl) is FFC:
        pa, ya = ctrl.pitch, ctrl.yaw
        p[23:43] = [pa._c_top, ya._c_top, pa._h_top, ya._h_top, pa._alpha, ya._alpha, pa.T, ya.T,
                    ctrl._d11, ctrl._mgL, ctrl._Jp, ctrl._mL2, ctrl._ktt, ctrl._kpt, ctrl._kpp,
                    ctrl._ktp, ctrl._i11, ctrl._i12, ctrl._i21, ctrl._i22]
    else:
        p[43:60] = [ctrl._a, ctrl._b, *ctrl.K[0], *ctrl.K[1], ctrl._g1, ctrl._g2, ctrl.T]
    if len(p) != N_PARAMS:
        raise AssertionError("ckernel.params: the packing does not match ckernel.c's layout")
    return p


def _arr(values):
    return (ctypes.c_double * max(1, len(values)))(*values)


def run(lib, ctrl, bench, servo, ref_th, ref_ps, phi_of, n_ticks: int, lo: float, hi: float,
        trace=None) -> tuple:
    """``kernel.run`` in C: the same return and the same object states afterwards. Lifecycle side
    (it packs, runs the C loop once, unpacks)."""
    T = bench.T
    plant = bench.plant
    is_ffc = type(ctrl) is FFC
    p = params(T, plant, bench.lag_beta, servo.phi_min, servo.phi_max, servo.max_step, ctrl, lo, hi)
    st = [0.0] * N_STATE
    st[0:14] = [plant.th, plant.ps, plant.thd, plant.psd, bench.thrust1, bench.thrust2, servo.phi,
                ctrl.u_theta, ctrl.u_psi, ctrl.u_theta_raw, ctrl.u_psi_raw, bench.phi, bench.th_m,
                bench.ps_m]
    flags = F_STOPS if plant.stops else 0
    if is_ffc:
        pa, ya = ctrl.pitch, ctrl.yaw
        flags |= F_FFC | (F_PHI_KNOWN if ctrl.phi_known else 0)
        m1, m2 = pa.m, ya.m
        eta1, eta2 = _arr(pa.eta), _arr(ya.eta)
        c1, c2 = _arr(pa._c), _arr(ya._c)
    else:
        flags |= F_FF_MEASURED if ctrl._ff_measured else 0
        st[14:21] = [ctrl.qd_th, ctrl.qd_ps, ctrl.prev_th, ctrl.prev_ps, ctrl.z_th, ctrl.z_ps,
                     1.0 if ctrl._fresh else 0.0]
        m1 = m2 = 0
        eta1 = eta2 = c1 = c2 = _arr(())
    segs1, segs2 = ref_th._segments, ref_ps._segments
    hold1 = [ref_th.initial] + [g0 + dg for _, _, g0, dg, _ in segs1]
    hold2 = [ref_ps.initial] + [g0 + dg for _, _, g0, dg, _ in segs2]
    if len(st) != N_STATE:
        raise AssertionError("ckernel.run: the packing does not match ckernel.c's layout")
    pa_ = _arr(p)
    sa = _arr(st)
    out = (ctypes.c_double * 2)()
    iout = (ctypes.c_long * 4)()
    every = trace.every if trace is not None else 0
    cap = -(-n_ticks // every) if every else 0
    tr = (ctypes.c_double * max(1, 10 * cap))()
    rc = lib.tdfh_run(pa_, sa, eta1, eta2, m1, m2, c1, c2,
                      _arr([x for sg in segs1 for x in sg]), _arr(hold1), len(segs1),
                      _arr([x for sg in segs2 for x in sg]), _arr(hold2), len(segs2),
                      _CASES[phi_of], _arr(_CASE2), len(_CASE2) // 2,
                      n_ticks, flags, out, iout, tr, every, cap)
    if rc == -1:
        raise ZeroDivisionError("float division by zero")
    st = sa[:N_STATE]
    sq_th, sq_ps = out[0], out[1]
    saturated, k, diverged, rows = iout[0], iout[1], bool(iout[2]), iout[3]
    if rows:
        flat = tr[:10 * rows]
        for j, name in enumerate(("t", "theta", "psi", "theta_ref", "psi_ref", "u_theta", "u_psi",
                                  "phi", "ise_theta", "ise_psi")):
            getattr(trace, name).extend(flat[j::10])
    ticks = k + 1 if n_ticks else 0
    # leave every object where the Python kernel (and the reference path) would have left it
    plant.th, plant.ps, plant.thd, plant.psd = st[0], st[1], st[2], st[3]
    bench.k += ticks
    bench.thrust1, bench.thrust2 = st[4], st[5]
    u_th, u_ps, u1, u2 = st[7], st[8], st[9], st[10]
    if ticks:
        bench.th_m, bench.ps_m = st[12], st[13]
        bench.cmd1 = bench.esc1 = u_th
        bench.cmd2 = bench.esc2 = u_ps
        bench.phi = st[11]
        servo.phi = st[6]
        servo.pulse = int(round(servo.center_us + st[6] * servo.us_per_rad))
    if is_ffc:
        pa.eta[:] = eta1[:m1 + 1]
        ya.eta[:] = eta2[:m2 + 1]
    else:
        (ctrl.qd_th, ctrl.qd_ps, ctrl.prev_th, ctrl.prev_ps, ctrl.z_th, ctrl.z_ps) = st[14:20]
        ctrl._fresh = st[20] != 0.0
    ctrl.u_theta, ctrl.u_psi = u_th, u_ps
    ctrl.u_theta_raw, ctrl.u_psi_raw = u1, u2
    return sq_th, sq_ps, sq_th, sq_ps, saturated, k, diverged


def _ptr(a):
    return a.ctypes.data_as(_D)


def batch_run(lib, p: list, q: list, ctrl, R, shape, uff, noise, n_ticks: int, delay: int,
              navg: int) -> list:
    """One run of the batch's tick in C (``tdfh_rt.sim.batch`` packs ``q`` and the per-tick arrays:
    C-contiguous float64 numpy arrays); returns ckernel.c's 16 result values. Lifecycle side."""
    import numpy as np       # lazy: the batched path has numpy already; the scalar path needs none
    if len(q) != N_BATCH:
        raise AssertionError("ckernel.batch_run: the packing does not match ckernel.c's layout")
    is_ffc = type(ctrl) is FFC
    if is_ffc:
        m = ctrl.pitch.m
        c1, c2 = _arr(ctrl.pitch._c), _arr(ctrl.yaw._c)
    else:
        m = 0
        c1 = c2 = _arr(())
    ring = (ctypes.c_double * (2 * (delay + 1)))()
    a_ring = (ctypes.c_double * (2 * max(1, navg)))()
    eta = (ctypes.c_double * (2 * (m + 1)))()
    res = (ctypes.c_double * 16)()
    for a in (R, shape, uff) + ((noise,) if noise is not None else ()):
        assert a.dtype == np.float64 and a.flags.c_contiguous
    lib.tdfh_batch_run(_arr(p), _arr(q), 1 if is_ffc else 0, m, c1, c2, _ptr(R), _ptr(shape),
                       _ptr(uff), _ptr(noise) if noise is not None else None, ring, a_ring, eta,
                       n_ticks, res)
    return res[:16]
