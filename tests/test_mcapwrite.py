"""The log's lean MCAP writer against mcap's Writer, and the command line's command-to-module table
(issue: offline speed). Unit tests: no daemon, no sidecar (those are in test_startup.py)."""

from __future__ import annotations

import argparse
import io
import random
import subprocess
import sys

import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tdfh_rt.cli import main as cli_main
from tdfh_rt.logs.mcapwrite import LeanWriter
from tdfh_rt.logs.scan import scan, writer_crcs


def _write(w) -> bytes:
    """The calls the run logger makes, in its order: schemas and channels, metadata, messages on
    two channels (one with jittered times), a flush in the middle, metadata at the end."""
    w.start(profile="", library="tdfh-rt test")
    s1 = w.register_schema("tdfh.Tick", "jsonschema", b'{"type":"object"}')
    s2 = w.register_schema("tdfh.Event", "jsonschema", b'{"type":"object","title":"e"}')
    c1 = w.register_channel("/tdfh/tick", "json", s1)
    c2 = w.register_channel("/tdfh/events", "json", s2, metadata={"k": "v"})
    w.add_metadata("tdfh-rt", {"version": "x", "case": "3"})
    rnd = random.Random(7)
    for i in range(6000):
        ch = c2 if i % 9 == 0 else c1
        t = 1_700_000_000_000_000_000 + i * 1_000_000 + (rnd.randint(0, 3) if ch == c2 else 0)
        w.add_message(ch, log_time=t, data=orjson.dumps({"seq": i, "u": rnd.random()}),
                      publish_time=t, sequence=i)
        if i == 2500:
            w.flush()
    w.add_metadata("tdfh-rt-summary", {"messages": "6000"})
    w.finish()


@pytest.mark.parametrize("comp", ["zstd", "none"])
def test_the_lean_writer_writes_the_bytes_of_the_mcap_library(comp):
    """Same calls, same chunk size, the library's zstd level (3): the same file, byte for byte."""
    ours, theirs = io.BytesIO(), io.BytesIO()
    _write(LeanWriter(ours, chunk_size=16384, compression=comp, level=3))
    _write(Writer(theirs, chunk_size=16384, compression=CompressionType.ZSTD if comp == "zstd"
                  else CompressionType.NONE, **writer_crcs(Writer)))
    assert len(ours.getvalue()) > 10000
    assert ours.getvalue() == theirs.getvalue()


def test_a_lean_file_at_the_log_level_reads_back_whole_with_the_library_and_the_walk():
    f = io.BytesIO()
    _write(LeanWriter(f, chunk_size=16384, compression="zstd", level=1))
    f.seek(0)
    reader = make_reader(f)
    summary = reader.get_summary()
    assert summary.statistics.message_count == 6000 and summary.statistics.chunk_count > 3
    seqs = [m.sequence for _, _, m in reader.iter_messages()]
    assert sorted(seqs) == list(range(6000))
    s = scan(f.getvalue())
    assert s.intact and s.data_crc == "ok" and s.summary_crc == "ok" and s.n_messages == 6000
    with pytest.raises(ValueError, match="compression"):
        LeanWriter(io.BytesIO(), compression="lz5")


@pytest.mark.parametrize("tail", [b"", b"\x06\x00\x00\x00ACTIVE"])
def test_a_run_of_records_is_the_bytes_of_one_message_each(tail):
    """``add_records`` (the logger's ticks, a batch at once) writes what ``add_message`` writes for
    each record, chunk boundaries included, and ``room`` says when a chunk closes."""
    rnd = random.Random(3)
    size = 254
    block = bytes(rnd.getrandbits(8) for _ in range(size * 700))
    times = [1_700_000_000_000_000_000 + i * 1_000_000 for i in range(700)]
    seqs = [(2**32 - 350 + i) & 0xFFFFFFFF for i in range(700)]
    one, many = io.BytesIO(), io.BytesIO()
    for f, bulk in ((one, False), (many, True)):
        w = LeanWriter(f, chunk_size=16384, compression="zstd", level=1)
        w.start(profile="", library="x")
        c0 = w.register_channel("/other", "json", 0)
        c = w.register_channel("/tdfh/tick", "ros1", w.register_schema("tdfh/Tick", "ros1msg", b"uint8 a"))
        k = 0
        for n in (1, 3, 0, 60, 200, 436):        # runs of several lengths, another channel between
            if bulk:
                assert w.room(size + len(tail)) >= 1
                w.add_records(c, times[k:k + n], seqs[k:k + n], block[k * size:(k + n) * size], size, tail)
            else:
                for i in range(k, k + n):
                    w.add_message(c, log_time=times[i], publish_time=times[i], sequence=seqs[i],
                                  data=block[i * size:(i + 1) * size] + tail)
            w.add_message(c0, log_time=times[k], publish_time=times[k], sequence=k, data=b"{}")
            k += n
        w.finish()
    assert k == 700 and one.getvalue() == many.getvalue()
    s = scan(many.getvalue())
    assert s.intact and s.chunks > 8 and s.n_messages == 706


def test_every_command_is_registered_by_the_module_the_command_line_imports_for_it():
    """``tdfh-rt CMD`` builds only CMD's module: the table must name the module of every command
    the full parser has (hil comes from an entry point and takes the full build)."""
    p = cli_main.build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    for name in cli_main.MODULE_ORDER:
        q = argparse.ArgumentParser()
        cli_main.command_module(name).register(q.add_subparsers())
        for command in q._actions[-1].choices:
            assert cli_main.COMMAND_MODULES[command] == name, command
    own = set(sub.choices) - {"sim", "bode", "check-config", "hil"}
    assert own == set(cli_main.COMMAND_MODULES)
    assert cli_main.ctl in cli_main.COMMANDS


def test_run_imports_only_its_own_command_module_and_no_entry_points():
    code = ("import sys\nfrom tdfh_rt.cli.main import build_parser\n"
            "p = build_parser('run')\np.parse_args(['run', '--lockstep'])\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('tdfh_rt.cli.') "
            "or m == 'importlib.metadata')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["tdfh_rt.cli.main", "tdfh_rt.cli.options", "tdfh_rt.cli.parser",
                                "tdfh_rt.cli.run"]
