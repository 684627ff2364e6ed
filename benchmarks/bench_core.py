"""Control-core figures: the FFC and LQR step() time. Prints one JSON document.

Target: FFC step <= 5 us median. The simulation speed and the 15-run table, measured against the
baseline closed loop, are in bench_offline.py. Not a test: nothing here asserts.
Usage: python benchmarks/bench_core.py
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def percentile(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def bench_step(name, cfg, n=200_000):
    from tdfh_rt.controllers import make_controller
    ctrl = make_controller(name, cfg)
    step = ctrl.step
    pc = time.perf_counter_ns
    samples = []
    th = -0.85
    for i in range(n):
        t0 = pc()
        step(th, -0.2, -0.8, 0.0, 0.0, -0.3, 0.0, 0.0, 0.1)
        samples.append(pc() - t0)
        th = -0.85 + 1e-6 * (i & 255)
    us = [s / 1000 for s in samples]
    return {"median_us": statistics.median(us), "p99_us": percentile(us, 0.99)}


def main() -> None:
    argparse.ArgumentParser(description=__doc__).parse_args()
    from tdfh_rt import config
    cfg, scen = config.load(None, "paper")
    out = {"python": sys.version.split()[0]}
    out["step"] = {name: bench_step(name, cfg) for name in ("ffc", "lqr-paper")}
    out["targets"] = {"ffc_step_median_us": 5.0}
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
