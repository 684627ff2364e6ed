"""`tdfh-rt report`: the figures and index.html of a run log, its figures against the run's own, and
bad files."""

import json
import os
import subprocess
import sys

import pytest

PNG = b"\x89PNG\r\n\x1a\n"
FIGURES = ["angles.png", "ise.png", "phi.png", "timing.png", "u.png"]


def tdfh(*args, timeout=300):
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    r = tdfh("sim", "--case", "3", "--duration", "4", "--log", str(d), "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    run = json.loads(r.stdout)["runs"][0]
    return d / os.path.basename(run["log"]), run


def test_report_writes_the_figures_and_the_summary(logged, tmp_path):
    path, run = logged
    out = tmp_path / "rep"
    r = tdfh("report", str(path), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(FIGURES + ["index.html"])
    assert all((out / n).read_bytes()[:8] == PNG for n in FIGURES)
    s = json.loads(r.stdout)
    assert (s["scenario"], s["case"], s["controller"]) == ("paper", 3, "ffc")
    assert len(s["runs"]) == 1 and s["runs"][0]["active_s"] == pytest.approx(4.0)
    # the ISE of the report is the run's own (summed in another order: equal to rounding)
    assert s["runs"][0]["ise_theta"] == pytest.approx(run["ise_theta"], rel=1e-9)
    assert s["runs"][0]["ise_psi"] == pytest.approx(run["ise_psi"], rel=1e-9)
    assert s["gaps"] == 0 and s["finished"]
    page = (out / "index.html").read_text()
    for n in FIGURES:
        assert f'src="{n}"' in page
    assert f"{run['ise_theta']:.6g}" in page and "Loop timing" in page


def test_sim_plot_uses_the_same_panels(tmp_path):
    # sim --plot and report draw with tdfh_rt.logs.plots' panels: both produce valid figures
    r = tdfh("sim", "--case", "2", "--duration", "2", "--plot", str(tmp_path), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "paper_case2_ffc.png").read_bytes()[:8] == PNG


def _foreign(p):
    from mcap.writer import Writer
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    return p


@pytest.mark.parametrize("make,needle", [
    (lambda d, log: d / "missing.mcap", "no such file"),
    (lambda d, log: (d / "text.mcap").write_text("hello") and d / "text.mcap", "not an MCAP file"),
    (lambda d, log: d, "is a folder"),
    (lambda d, log: _foreign(d / "foreign.mcap"), "not a tdfh-rt run log"),
    (lambda d, log: (d / "cut.mcap").write_bytes(log.read_bytes()[:len(log.read_bytes()) // 2])
     and d / "cut.mcap", "log recover"),
])
def test_bad_files_exit_2(logged, tmp_path, make, needle):
    target = make(tmp_path, logged[0])
    r = tdfh("report", str(target), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr and r.stdout == ""


def test_an_unwritable_out_folder_exits_2(logged, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = tdfh("report", str(logged[0]), "--out", str(blocker))
    assert r.returncode == 2 and "not a folder" in r.stderr and "Traceback" not in r.stderr


def test_timing_histogram_bins_keep_the_tail():
    """The wake axis used to end at the 99.99th percentile: a 62 us outlier among 1 us ticks was
    clipped out of sight. Every value, the max included, now falls inside the bins."""
    import numpy as np
    from tdfh_rt.logs.report import tail_bins
    v = np.concatenate([np.full(100_000, 0.3), np.linspace(0.5, 1.2, 1000), [62.0]])
    edges = tail_bins(v)
    counts, _ = np.histogram(v, bins=edges)
    assert counts.sum() == v.size and edges[-1] >= 62.0 and edges[0] <= 0.3
    assert counts[-1] == 1                       # the outlier, alone in the last bin
