"""Nothing already written is lost: every command's output file that exists is kept as NAME.bak
(then NAME.bak.1, ...) before it is replaced, and the command names the backup. Through the real
commands; the logs (--log, --stats-json, log recover) are refused instead (test_daemon, test_cli)."""

import json
import os
import subprocess
import sys

import pytest

from tdfh_rt.fileio import backups_since, previous_note, write_output

PY = sys.executable


def env():
    return {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}


def cmd(*args, module="tdfh_rt", timeout=300):
    return subprocess.run([PY, "-m", module, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env())


def plant_earlier(path, text="earlier output\n"):
    """An earlier output at ``path``, with its own permissions to check the backup keeps them."""
    path.write_text(text)
    os.chmod(path, 0o640)
    return text


def assert_kept(path, text, said):
    bak = path.with_name(path.name + ".bak")
    assert bak.read_text() == text and (bak.stat().st_mode & 0o777) == 0o640
    assert path.read_bytes() != text.encode()
    assert f"the previous file is {bak}" in said or str(bak) in said, said
    return bak


def test_write_output_keeps_every_earlier_version(tmp_path):
    p = tmp_path / "out.txt"
    assert write_output(p, "one\n") is None and p.read_text() == "one\n"
    before = set(os.listdir(tmp_path))
    assert write_output(p, "two\n") == tmp_path / "out.txt.bak"
    assert write_output(p, "three\n") == tmp_path / "out.txt.bak.1"
    assert [p.read_text(), (tmp_path / "out.txt.bak").read_text(),
            (tmp_path / "out.txt.bak.1").read_text()] == ["three\n", "one\n", "two\n"]
    assert backups_since(tmp_path, before) == [tmp_path / "out.txt.bak", tmp_path / "out.txt.bak.1"]
    assert previous_note([None]) == ""
    assert previous_note([tmp_path / "a.bak", None, tmp_path / "b.bak"]) == \
        f" (the previous files are {tmp_path / 'a.bak'}, {tmp_path / 'b.bak'})"


def test_sim_plot_keeps_the_earlier_figures(tmp_path):
    pytest.importorskip("matplotlib")
    d = tmp_path / "plots"
    d.mkdir()
    png = d / "paper_case1_ffc.png"
    text = plant_earlier(png)
    r = cmd("sim", "--case", "1", "--duration", "2", "--plot", d, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert png.read_bytes().startswith(b"\x89PNG")
    assert_kept(png, text, r.stderr)


def test_bode_plot_keeps_the_earlier_figure(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "bode.png"
    text = plant_earlier(out)
    r = cmd("bode", "--plot", out)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes().startswith(b"\x89PNG")
    assert_kept(out, text, r.stderr)


def test_tune_out_and_report_keep_the_earlier_files(tmp_path):
    out, rep = tmp_path / "tuned.toml", tmp_path / "tune.json"
    t_out = plant_earlier(out, "# my hand-made preset\n")
    t_rep = plant_earlier(rep, "{}\n")
    r = cmd("tune", "--budget", "8", "--popsize", "4", "--duration", "0.3", "--no-progress",
            "--jobs", "1", "--out", out, "--report", rep)
    assert r.returncode == 0, r.stderr
    assert "# tdfh-rt tune" in out.read_text() and "history" in json.loads(rep.read_text())
    assert_kept(out, t_out, r.stdout)
    assert_kept(rep, t_rep, r.stdout)


def test_study_out_keeps_the_earlier_results(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    table = plant_earlier(d / "table.md", "| my earlier study |\n")
    r = cmd("study", "robustness", "--controller", "ffc-paper", "--samples", "2", "--duration", "0.5",
            "--no-progress", "--jobs", "1", "--out", d)
    assert r.returncode == 0, r.stderr
    assert "| ffc-paper |" in (d / "table.md").read_text()
    assert_kept(d / "table.md", table, r.stderr)


def test_report_out_keeps_the_earlier_page(tmp_path):
    pytest.importorskip("matplotlib")
    log = tmp_path / "run.mcap"
    r = cmd("run", "--lockstep", "--case", "1", "--duration", "1", "--log", log, "--json")
    assert r.returncode == 0, r.stderr
    d = tmp_path / "rep"
    d.mkdir()
    page = plant_earlier(d / "index.html", "<p>my notes</p>\n")
    fig = plant_earlier(d / "timing.png", "my earlier figure\n")
    r = cmd("report", log, "--out", d)
    assert r.returncode == 0, r.stderr
    assert "<!doctype html>" in (d / "index.html").read_text()
    assert_kept(d / "index.html", page, r.stderr)
    assert_kept(d / "timing.png", fig, r.stderr)


def test_hil_summary_json_keeps_the_earlier_summary(tmp_path):
    out = tmp_path / "s.json"
    text = plant_earlier(out, '{"earlier": true}\n')
    r = cmd("serial", "--link", tmp_path / "p.pty", "--duration", "0.3", "--summary-json", out,
            module="hil", timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["ended"] == "duration"
    assert_kept(out, text, r.stderr)


def test_service_render_keeps_the_earlier_unit(tmp_path):
    out = tmp_path / "tdfh-rt.service"
    text = plant_earlier(out, "[Unit]\nDescription=my edited unit\n")
    r = cmd("service", "render", "--exec", sys.executable, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "ExecStart=" in out.read_text()
    assert_kept(out, text, r.stderr)
    r = cmd("service", "render", "-o", tmp_path / "no" / "x.service")
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr
