"""``tdfh-rt study identify``: do the intervals of ``identify`` mean what they say? (design side)

Takes the plants (``PLANTS``, fixed before any result was seen), the seeds and the run length; records
the operator guide's chirp and steps runs per plant and seed through ``tdfh-rt run --lockstep`` on
``sim://?actuation=realistic``, identifies them with the realistic actuator model, and gives per
parameter the interval coverage, the accuracy and the one-run verdict. See docs/identification.md
(section "The study").
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tdfh_rt.fileio import write_atomic


#: factors on Table 1; each perturbed plant moves every constant by 15-30 %, in mixed directions
PLANTS: dict[str, dict[str, float]] = {
    "table1": {},
    "plus": dict(J_theta=1.25, J_psi=0.80, B_theta=1.30, B_psi=0.75, k_tt=1.15, k_pt=0.70,
                 k_pp=1.20, k_tp=0.75),
    "minus": dict(J_theta=0.75, J_psi=1.30, B_theta=0.70, B_psi=1.25, k_tt=0.85, k_pt=1.30,
                  k_pp=0.80, k_tp=1.30),
}
COVERAGE_MIN = 0.90
MEDIAN_MAX = 3.0    # % median error per parameter and plant
WORST_MAX = 5.0     # % worst error


def true_plant(name: str) -> dict[str, float]:
    from tdfh_rt.design.identify import PARAMS  # lazy: numpy, off --help
    from tdfh_rt.control.model import PlantParams  # lazy: numpy, off --help
    base = PlantParams()
    f = PLANTS[name]
    return {k: getattr(base, k) * f.get(k, 1.0) for k in PARAMS}


#: the noise seed of plant i is the case's seed plus NOISE_STRIDE * i (table1, i = 0, keeps the seed):
#: every case has its own noise sequence, so the cases of a study are independent samples
NOISE_STRIDE = 10_000_000
#: the steps run's noise seed is the chirp run's plus this
STEPS_OFFSET = 10_000


def noise_seed(kind: str, plant: str, seed: int) -> int:
    """The bench's noise seed for one run of one case (``sim://?...&seed=N``)."""
    return seed + NOISE_STRIDE * list(PLANTS).index(plant) + (0 if kind == "chirp" else STEPS_OFFSET)


def record(kind: str, plant: str, seed: int, duration: float, folder: Path) -> Path:
    """One logged run through ``tdfh-rt run``, as the operator records it (kept if already there; the
    name carries the noise seed, so a folder from a study of another design is never reused)."""
    noise = noise_seed(kind, plant, seed)
    log = folder / f"{plant}-s{seed}-{kind}-{duration:g}s-n{noise}.mcap"
    if log.exists():
        return log
    cfg = folder / f"plant-{plant}.toml"
    if not cfg.exists():
        write_atomic(cfg, "[plant]\n" + "".join(f"{k} = {v!r}\n" for k, v in true_plant(plant).items()))
    case = "3" if kind == "chirp" else "1"
    # a name of this process's own: two studies recording into one folder never share (or delete)
    # each other's unfinished file; the last to finish replaces the log with an equal one
    part = log.with_name(f"{log.stem}.{os.getpid()}.part.mcap")
    with tempfile.TemporaryDirectory(prefix="tdfh-study-") as sock_dir:
        env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", "run", "--lockstep", "--config", str(cfg),
                            "--excitation", kind, "--case", case, "--duration", f"{duration:g}",
                            "--backend", f"sim://?actuation=realistic&seed={noise}",
                            "--log", str(part), "--json", "--ctl-socket", str(Path(sock_dir) / "ctl.sock")],
                           capture_output=True, text=True, timeout=30 * duration + 120, env=env)
    if r.returncode != 0:
        part.unlink(missing_ok=True)
        raise RuntimeError(f"tdfh-rt run {kind} for plant {plant}, seed {seed} failed: {r.stderr.strip()}")
    part.rename(log)
    return log


def actuator_model() -> dict:
    """The actuator flags matching ``sim://?actuation=realistic`` (the config's REALISTIC set)."""
    from tdfh_rt.config import REALISTIC, Config  # lazy: pydantic, kept off tdfh-rt --help
    return dict(lag=REALISTIC["rotor_lag"], hold=Config().actuation.esc_period_ticks,
                delay=REALISTIC["input_delay"])


def _score(res, truth: dict) -> dict:
    from tdfh_rt.design.identify import PARAMS  # lazy: numpy, off --help
    err = {k: 100.0 * (res.values[k] - truth[k]) / abs(truth[k]) for k in PARAMS}
    cover = {k: bool(abs(res.values[k] - truth[k]) <= res.ci95[k]) for k in PARAMS}
    return {"values": res.values, "ci95": res.ci95, "error_percent": err, "covered": cover,
            "undetermined": res.undetermined, "warnings": res.warnings,
            "validation": {k: list(v) for k, v in res.validation.items()}}


def one_case(plant: str, seed: int, duration: float, folder: str, one_run: bool = True) -> dict:
    """Record (or reuse) the two runs of one plant and seed, identify, and score against the truth."""
    from tdfh_rt.design.identify import PARAMS, REL_CI_WARN, IdentifyError, identify  # lazy: numpy, off --help
    from tdfh_rt.control.model import PlantParams  # lazy: numpy, off --help
    from tdfh_rt.logs.reader import load  # lazy: numpy, off --help
    folder = Path(folder)
    act = actuator_model()
    truth = true_plant(plant)
    base = PlantParams()
    m, L, g = base.m, base.L, base.g
    table1 = {k: getattr(base, k) for k in PARAMS}
    logs = [load(record(kind, plant, seed, duration, folder)) for kind in ("chirp", "steps")]
    t0 = time.perf_counter()
    res = identify(logs, m, L, g, compare=table1, names=["chirp", "steps"], **act)
    wall = time.perf_counter() - t0
    out = {"plant": plant, "seed": seed, "identify_seconds": wall, **_score(res, truth)}
    if one_run:
        try:
            r1 = identify(logs[:1], m, L, g, compare=table1, names=["chirp"], **act)
            one = _score(r1, truth)
            one["refused"] = None
        except IdentifyError as e:
            one = {"refused": str(e), "undetermined": list(PARAMS), "error_percent": {}}
        # confident and wrong: not named as undetermined, yet off by more than the warning bound
        one["confident_wrong"] = [k for k, e in one["error_percent"].items()
                                  if k not in one["undetermined"] and abs(e) > 100 * REL_CI_WARN]
        out["one_run"] = one
    return out


def _method_tag() -> str:
    """A short hash of the identification code as imported: a case result kept in the folder is
    reused only when it was computed by the same ``identify.py``."""
    return hashlib.sha256((Path(__file__).parent / "identify.py").read_bytes()).hexdigest()[:10]


METHOD_TAG = _method_tag()


def _logs_tag(paths) -> str:
    """A short hash of the logs' contents: a kept result is reused only for the logs it came from."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:10]


def result_path(plant: str, seed: int, duration: float, folder: str, one_run: bool) -> Path:
    """Where the case's result is kept: named by ``identify.py`` and by the logs (recorded if missing),
    so a result is reused only by the same code on the same logs."""
    logs = [record(kind, plant, seed, duration, Path(folder)) for kind in ("chirp", "steps")]
    return Path(folder) / (f"{plant}-s{seed}-{duration:g}s-{'one' if one_run else 'two'}-{METHOD_TAG}-"
                           f"{_logs_tag(logs)}.json")


def cached_case(plant: str, seed: int, duration: float, folder: str, one_run: bool) -> dict:
    """``one_case``, its result kept as JSON beside the logs (``result_path``: reused by the next study
    with the same ``identify.py`` on the same logs)."""
    f = result_path(plant, seed, duration, folder, one_run)
    if f.exists():
        return json.loads(f.read_text())
    c = one_case(plant, seed, duration, folder, one_run)
    write_atomic(f, json.dumps(c))
    return c


def study(seeds: int, plants: list[str], duration: float, folder: str, jobs: int = 1,
          one_run: int = 0, first_seed: int = 1, progress=None) -> dict:
    """Every (plant, seed) case, in ``jobs`` processes; the chirp run is also identified alone for
    the first ``one_run`` seeds of each plant. Returns the cases and the summary."""
    # seed by seed across the plants, so that a study cut short still covers every plant
    tasks = [(p, s, s < first_seed + one_run) for s in range(first_seed, first_seed + seeds) for p in plants]
    cases = []
    if jobs <= 1:
        for i, (p, s, one) in enumerate(tasks):
            cases.append(cached_case(p, s, duration, folder, one))
            if progress:
                progress(i + 1, len(tasks))
    else:
        with ProcessPoolExecutor(jobs) as ex:
            futs = [ex.submit(cached_case, p, s, duration, folder, one) for p, s, one in tasks]
            for i, f in enumerate(futs):
                cases.append(f.result())
                if progress:
                    progress(i + 1, len(tasks))
    return {"plants": plants, "seeds": seeds, "first_seed": first_seed, "duration": duration,
            "cases": cases, "summary": summarize(cases, plants)}


def summarize(cases: list[dict], plants: list[str]) -> dict:
    from tdfh_rt.design.identify import PARAMS  # lazy: numpy, off --help
    import numpy as np  # lazy: numpy, off --help
    cov, acc = {}, {}
    for k in PARAMS:
        cov[k] = {}
        acc[k] = {}
        for p in plants + ["all"]:
            cs = [c for c in cases if p in ("all", c["plant"])]
            if not cs:
                continue
            e = np.abs([c["error_percent"][k] for c in cs])
            cov[k][p] = [sum(c["covered"][k] for c in cs), len(cs)]
            acc[k][p] = {"median": float(np.median(e)), "worst": float(e.max())}
    one = {}
    for p in plants:
        cs = [c["one_run"] for c in cases if c["plant"] == p and "one_run" in c]
        if cs:
            one[p] = {"cases": len(cs),
                      "all_determined": sum(not c["undetermined"] for c in cs),
                      "named_undetermined": sum(bool(c["undetermined"]) for c in cs),
                      "confident_wrong": sum(bool(c["confident_wrong"]) for c in cs),
                      "undetermined_counts": {k: sum(k in c["undetermined"] for c in cs) for k in PARAMS}}
    walls = [c["identify_seconds"] for c in cases]
    verdict = {
        "coverage": all(cov[k]["all"][0] >= COVERAGE_MIN * cov[k]["all"][1] for k in PARAMS),
        "coverage_each_plant": all(cov[k][p][0] >= COVERAGE_MIN * cov[k][p][1]
                                   for k in PARAMS for p in plants if p in cov[k]),
        "accuracy": all(acc[k][p]["median"] <= MEDIAN_MAX and acc[k][p]["worst"] <= WORST_MAX
                        for k in PARAMS for p in plants if p in acc[k]),
        "one_run_never_confident_wrong": all(o["confident_wrong"] == 0 for o in one.values()),
    }
    return {"coverage": cov, "accuracy": acc, "one_run": one, "verdict": verdict,
            "identify_seconds_median": float(np.median(walls)) if walls else math.nan}


def format_tables(res: dict) -> str:
    from tdfh_rt.design.identify import PARAMS  # lazy: numpy, off --help
    s = res["summary"]
    plants = res["plants"]
    cols = plants + ["all"]
    out = [f"identification study: {res['seeds']} seeds x {len(plants)} plants, chirp (case 3) + steps "
           f"runs of {res['duration']:g} s, sim://?actuation=realistic",
           "", "95 % interval covers the truth (cases):",
           "| parameter | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for k in PARAMS:
        cells = []
        for p in cols:
            a, n = s["coverage"][k].get(p, (0, 0))
            cells.append(f"{a}/{n} ({100 * a / n:.0f} %)" if n else "-")
        out.append(f"| {k} | " + " | ".join(cells) + " |")
    out += ["", "error of the estimate, |%|, median / worst:",
            "| parameter | " + " | ".join(plants) + " |", "|---" * (len(plants) + 1) + "|"]
    for k in PARAMS:
        out.append(f"| {k} | " + " | ".join(f"{s['accuracy'][k][p]['median']:.3f} / "
                                           f"{s['accuracy'][k][p]['worst']:.3f}" if p in s["accuracy"][k]
                                           else "-" for p in plants) + " |")
    if s["one_run"]:
        out += ["", "chirp run alone (case 3):",
                "| plant | all determined | named undetermined | confident and wrong | most often named |",
                "|---|---|---|---|---|"]
        for p, o in s["one_run"].items():
            named = ", ".join(f"{k} {n}" for k, n in sorted(o["undetermined_counts"].items(),
                                                              key=lambda kv: -kv[1]) if n)
            out.append(f"| {p} | {o['all_determined']}/{o['cases']} | {o['named_undetermined']}/{o['cases']} "
                       f"| {o['confident_wrong']}/{o['cases']} | {named or '-'} |")
    v = s["verdict"]
    out += ["", f"identify on the two runs: median {s['identify_seconds_median']:.1f} s wall",
            "verdict: " + ", ".join(f"{k} {'yes' if ok else 'NO'}" for k, ok in v.items())]
    return "\n".join(out)
