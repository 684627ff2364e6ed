"""The robustness study: seeded sampling, the stability rule, results on local and Dask executors."""

import json
import socket
import subprocess
import sys

import numpy as np
import pytest

from tdfh_rt import config
from tdfh_rt.sim.executors import DaskExecutor, LocalExecutor
from tdfh_rt.design.margins import ROBUST_PARAMS
from tdfh_rt.design.study import draw_samples, format_table, robustness, run_held, run_stable, write_outputs

CFG, SCEN = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})


def strip(res):
    """Everything but the wall-clock figures."""
    meta = {k: v for k, v in res["meta"].items() if k != "wall_seconds"}
    return {"meta": meta, "samples": res["samples"], "runs": res["runs"], "summary": res["summary"]}


def test_samples_are_a_seeded_latin_hypercube_in_range():
    n = 20
    s = draw_samples(n, seed=4, spread=0.3, phi_max=0.8)
    assert s == draw_samples(n, seed=4, spread=0.3, phi_max=0.8)
    assert s != draw_samples(n, seed=5, spread=0.3, phi_max=0.8)
    cols = {p: np.array([x["factors"][p] for x in s]) for p in ROBUST_PARAMS}
    cols["phi"] = np.array([x["phi_amp"] for x in s]) / 0.8 * 0.6 + 0.7   # same [0.7, 1.3] scale
    for name, v in cols.items():
        assert v.min() >= 0.7 and v.max() <= 1.3, name
        # Latin hypercube: exactly one sample in each of the n equal strata of every dimension
        strata = np.floor((v - 0.7) / 0.6 * n).astype(int)
        assert sorted(strata) == list(range(n)), name
    assert len({x["seed"] for x in s}) == n


def test_stability_and_held_rules():
    ok = {"diverged": False, "linear_stable": True, "tail_max_err_theta": 0.1, "tail_max_err_psi": 0.2,
          "tail_saturated_fraction": 0.0}
    assert run_stable(ok) and run_held(ok)
    assert not run_stable(dict(ok, diverged=True)) and not run_held(dict(ok, diverged=True))
    assert not run_stable(dict(ok, linear_stable=False)) and run_held(dict(ok, linear_stable=False))
    assert run_stable(dict(ok, tail_max_err_theta=0.7)) and not run_held(dict(ok, tail_max_err_theta=0.7))
    assert not run_held(dict(ok, tail_max_err_psi=3.0))
    assert not run_held(dict(ok, tail_saturated_fraction=0.5))


def test_a_small_study_reports_percentiles_and_stability():
    res = robustness(CFG, SCEN, ["ffc-paper", "lqr-paper"], samples=6, seed=1, duration=1.0, tail=0.5,
                     chunk=4, progress=False)
    assert len(res["runs"]) == 12
    for name in ("ffc-paper", "lqr-paper"):
        s = res["summary"][name]
        assert 0.0 <= s["stable_fraction"] <= 1.0 and 0.0 <= s["linear_stable_fraction"] <= 1.0
        p = s["ise_total"]
        assert p["p50"] <= p["p90"] <= p["p99"]
        runs = [r for r in res["runs"] if r["controller"] == name]
        tot = sorted(r["ise_theta_true"] + r["ise_psi_true"] for r in runs)
        assert p["p50"] == tot[2]       # inverted-CDF percentile: the 3rd of 6
        assert [r["sample"] for r in runs] == list(range(6))
    # the same samples for every controller: same phi amplitudes
    amps = {n: [r["phi_amp"] for r in res["runs"] if r["controller"] == n] for n in ("ffc-paper", "lqr-paper")}
    assert amps["ffc-paper"] == amps["lqr-paper"]
    table = format_table(res)
    assert "| ffc-paper |" in table and "stayed stable" in table and "held" in table
    again = robustness(CFG, SCEN, ["ffc-paper", "lqr-paper"], samples=6, seed=1, duration=1.0, tail=0.5,
                       chunk=5, progress=False)
    assert strip(again)["runs"] == strip(res)["runs"]   # chunking does not change the results


def test_an_instability_is_a_result_not_a_failure():
    """+-80 % plant error is far beyond our LQR's 3.5 dB upper margin at U_theta: some runs go unstable,
    and the study reports them."""
    res = robustness(CFG, SCEN, ["lqr"], samples=8, seed=0, spread=0.8, phi_max=0.0, duration=4.0,
                     tail=1.0, progress=False)
    s = res["summary"]["lqr"]
    assert s["linear_stable_fraction"] < 1.0
    assert 0.0 < s["stable_fraction"] < 1.0
    assert s["unstable_samples"]
    unstable = [r for r in res["runs"] if not r["stable"]]
    assert all(r["linear_rho"] >= 1.0 or r["diverged"] for r in unstable)
    # the unstable samples are the ones with the largest gain on U_theta (k_tt, k_pt up)
    gain = {x["index"]: x["factors"]["k_tt"] for x in res["samples"]}
    worst_stable = max(gain[r["sample"]] for r in res["runs"] if r["stable"])
    assert min(gain[i] for i in s["unstable_samples"]) > 1.0
    assert worst_stable < max(gain[i] for i in s["unstable_samples"])


def test_outputs_and_figures(tmp_path):
    res = robustness(CFG, SCEN, ["ffc-paper"], samples=3, seed=2, duration=0.5, tail=0.2, progress=False)
    write_outputs(res, tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["ise_cdf.png", "ise_vs_phi.png", "results.json", "stable_vs_phi.png", "table.md"]
    for n in names:
        if n.endswith(".png"):
            assert (tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["summary"]["ffc-paper"]["runs"] == 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dask_local_cluster_gives_the_local_results():
    distributed = pytest.importorskip(
        "distributed", reason="Dask distributed is not installed (optional extra tdfh-rt[cluster])")
    kw = dict(samples=4, seed=3, duration=0.5, tail=0.2, chunk=3, progress=False)
    local = robustness(CFG, SCEN, ["ffc-paper", "lqr-paper"], executor=LocalExecutor(1), **kw)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", scheduler_port=_free_port(),
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        from tdfh_rt.sim.executors import make_executor
        ex = make_executor("dask://" + address[len("tcp://"):])
        assert isinstance(ex, DaskExecutor)
        with ex:
            remote = robustness(CFG, SCEN, ["ffc-paper", "lqr-paper"], executor=ex, **kw)
    assert strip(remote) == strip(local)


def tdfh(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_study_command(tmp_path):
    r = tdfh("study", "robustness", "--controller", "ffc-paper,lqr-tuned", "--samples", "3",
             "--duration", "0.5", "--no-progress", "--jobs", "1", "--out", str(tmp_path / "s"))
    assert r.returncode == 0, r.stderr
    assert "| lqr-tuned |" in r.stdout
    assert "held: over the whole 0.5 s run the true error" in r.stdout   # shorter than the 30 s tail
    assert (tmp_path / "s" / "table.md").exists()


@pytest.mark.parametrize("args,needle", [
    (["study"], "name a study"),
    (["study", "fragility"], "invalid choice"),
    (["study", "robustness", "--samples", "0"], "--samples: 0"),
    (["study", "robustness", "--spread", "1.5"], "--spread: 1.5"),
    (["study", "robustness", "--spread", "0"], "--spread: 0"),
    (["study", "robustness", "--phi-max", "2"], "--phi-max: 2"),
    (["study", "robustness", "--phi-max", "nan"], "--phi-max"),
    (["study", "robustness", "--controller", "pid"], "unknown controller 'pid'"),
    (["study", "robustness", "--executor", "dask://nohost"], "dask://HOST:PORT"),
    (["study", "robustness", "--out", "/proc/version"], "not a folder"),
    (["study", "robustness", "--seed", "-1"], "--seed"),
])
def test_study_bad_input_exits_2(args, needle, capsys):
    from tdfh_rt.cli.main import main
    assert main([*args, "--no-progress"] if len(args) > 1 and args[1] == "robustness" else args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


# ------------------------------------------------------------------------------- ISE against effort

def test_equal_effort_interpolates_the_lqr_curve_in_log_log():
    from tdfh_rt.design.study import equal_effort
    # an LQR curve ISE = 2 / effort (a power law is a straight line in log-log, so exact)
    lqr = [{"feasible": True, "effort": e, "ise": 2.0 / e} for e in (1.0, 4.0, 16.0)]
    ffc = [{"feasible": True, "effort": 2.0, "ise": 0.5}, {"feasible": True, "effort": 8.0, "ise": 0.1},
           {"feasible": True, "effort": 40.0, "ise": 0.01}, {"feasible": False}]
    eq = equal_effort({"ffc": ffc, "lqr": lqr})
    assert len(eq) == 3
    assert eq[0]["ise_lqr"] == pytest.approx(1.0) and eq[0]["ratio_lqr_over_ffc"] == pytest.approx(2.0)
    assert eq[1]["ise_lqr"] == pytest.approx(0.25) and eq[1]["ratio_lqr_over_ffc"] == pytest.approx(2.5)
    assert eq[2]["ise_lqr"] is None            # outside the LQR's span: no extrapolation


def test_effort_curve_points_are_the_designs_tune_chooses_at_each_weight():
    from tdfh_rt.design.study import effort_curve
    from tdfh_rt.design.tune import Objective, tune
    kw = dict(budget=8, popsize=4, seed=3, duration=0.3, progress=False)
    with LocalExecutor(2) as ex:
        res = effort_curve(CFG, SCEN, [0.001, 0.05], executor=ex, **kw)
        direct = tune(CFG, SCEN, kinds=("ffc", "lqr"), executor=ex, objective=Objective(effort_weight=0.05),
                      **kw)
    for k in ("ffc", "lqr"):
        p = res["points"][k][1]
        b = direct.best.get(k)
        assert p["feasible"] == bool(b)
        if b:
            assert (p["ise"], p["effort"], p["design"]) == (b["ise"], b["effort"], b["design"])
            assert p["pm_deg"] >= 30.0
    assert [p["effort_weight"] for p in res["points"]["ffc"]] == [0.001, 0.05]


def test_study_effort_command_writes_its_outputs_and_refuses_bad_weights(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "study", "effort", "--budget", "8", "--popsize", "4",
                        "--duration", "0.3", "--weights", "0.001,0.01", "--no-progress", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "| effort weight | FFC effort | FFC ISE | LQR effort | LQR ISE |" in r.stdout
    assert {p.name for p in tmp_path.iterdir()} >= {"results.json", "table.md", "ise_vs_effort.png"}
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["meta"]["weights"] == [0.001, 0.01] and res["meta"]["output_average"] == 20
    for args, needle in ((["--weights", "0.002"], "at least two"), (["--weights", "a,b"], "--weights"),
                         (["--weights", "0.1,-1"], "at least two"), (["--budget", "2"], "--budget")):
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", "study", "effort", *args, "--no-progress"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
