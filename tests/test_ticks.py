"""The /tdfh/tick message (``tdfh_rt.logs.ticks``): its ROS 1 schema from the record layout, the
payload (the ring's bytes and the state's name), the one decoder of the binary and the old JSON
ticks, an independent ROS 1 decoder (mcap-ros1-support) on the same file, bad payloads, and the
logger's batch path against its per-record checks. Unit tests: no daemon, no sidecar process (the
end-to-end runs are in test_logging.py)."""

from __future__ import annotations

import math
import struct

import orjson
import pytest
from mcap.reader import make_reader
from support import ros1_ticks

from tdfh_rt import ipc
from tdfh_rt.logs import reader
from tdfh_rt.logs import ticks as tickcodec
from tdfh_rt.sidecar import mcaplog
from tdfh_rt.sidecar.mcaplog import McapLogger

ROS1 = {"Q": "uint64", "d": "float64", "B": "uint8", "H": "uint16", "I": "uint32", "q": "int64"}
T0 = 1_700_000_000_000_000_000


def record(seq, *, state=2, flags=0, sseq=None, t_loop=None, **fields) -> tuple:
    """A record as the ring hands it over (packed and unpacked), every field set apart."""
    rec = ipc.TickRecord()
    rec.seq, rec.state, rec.flags = seq, state, flags
    rec.sample_seq = seq & 0xFFFFFFFF if sseq is None else sseq
    rec.t_loop = seq * 1e-3 if t_loop is None else t_loop
    rec.t = rec.t_loop - 0.1
    rec.theta, rec.psi, rec.u_theta, rec.phi = 0.01 * seq, -0.5, 12.5, 1e-300
    rec.wake_ns, rec.compute_ns, rec.pulse_mr, rec.mode = -1234, 2**62, 1500, 1
    for k, v in fields.items():
        setattr(rec, k, v)
    return ipc.RECORD_STRUCT.unpack(ipc.RECORD_STRUCT.pack(*(getattr(rec, n) for n in ipc.FIELD_NAMES)))


def expected(r) -> dict:
    """What a reader gives for record ``r``: its fields (None for a non-finite float) and the name."""
    d = {n: (None if isinstance(v, float) and not math.isfinite(v) else v)
         for n, v in zip(ipc.FIELD_NAMES, r)}
    state = r[ipc.FIELD_INDEX["state"]]
    d["state_name"] = ipc.STATE_NAMES[state] if state < len(ipc.STATE_NAMES) else str(state)
    return d


def batch(records, raw: bool):
    """Records as the ring's ``pop_into`` gives them (with ``raw``), or as a plain list."""
    if not raw:
        return list(records)
    b = ipc.RecordBatch(records)
    b.raw = b"".join(ipc.RECORD_STRUCT.pack(*r) for r in records)
    return b


def write_log(path, chunks, *, bulk=True, compression="zstd", chunk_size=16 * 1024) -> dict:
    """A log of the batches ``chunks`` at a fixed start time and without timed flushes (so two
    logs of the same records are the same bytes); returns the logger's summary."""
    lg = McapLogger(str(path), {"config": {}}, {"version": "test"}, flush_interval=1e9,
                    chunk_size=chunk_size, compression=compression, reasons=("none", "a", "b", "c"))
    lg._bulk = lg._bulk and bulk
    for c in chunks:
        lg.consume(c)
    return lg.close()


def read_ticks(path) -> list[dict]:
    return reader.load(path).ticks


# ----------------------------------------------------------------------------------- the message

def test_the_schema_is_made_from_the_record_layout():
    assert (tickcodec.SCHEMA_NAME, tickcodec.SCHEMA_ENCODING, tickcodec.ROS1) == ("tdfh/Tick", "ros1msg", "ros1")
    lines = tickcodec.msgdef().splitlines()
    assert lines == [f"{ROS1[c]} {n}" for n, c in ipc.RECORD_FIELDS] + ["string state_name"]
    assert tickcodec.FIXED == ipc.RECORD_SIZE + 4
    assert tickcodec.KEYS == ipc.FIELD_NAMES + ("state_name",)


def test_a_payload_is_the_ring_record_then_the_name_and_reads_back_as_a_json_tick_did():
    r = record(2**64 - 1, sseq=2**32 - 1, theta=math.nan, psi=math.inf, u_psi=-math.inf, e_psi=-0.0,
               flags=0xFFFF, pulse_servo=65535)
    data = tickcodec.encode(r)
    assert data == ipc.RECORD_STRUCT.pack(*r) + struct.pack("<I", 6) + b"ACTIVE"
    d = tickcodec.decode_one("ros1", data)
    assert d == expected(r) and list(d) == list(tickcodec.KEYS)
    assert d["theta"] is None and d["psi"] is None and d["u_psi"] is None and d["theta_true"] is None
    assert math.copysign(1.0, d["e_psi"]) == -1.0 and d["seq"] == 2**64 - 1
    # a decoded tick written again: None goes back as NaN (an infinity is not known any more)
    assert tickcodec.decode_one("ros1", tickcodec.encode_dict(d)) == d
    # the state's name: any the loop has, an unknown code as its number, or the one given
    for state, name in list(enumerate(ipc.STATE_NAMES)) + [(9, "9")]:
        assert tickcodec.decode_one("ros1", tickcodec.encode(record(1, state=state)))["state_name"] == name
    assert tickcodec.decode_one("ros1", tickcodec.encode(r, "X"))["state_name"] == "X"
    # the JSON ticks of the logs before: orjson's values, as the readers always read them
    j = orjson.dumps(d)
    assert tickcodec.decode("json", [j, j]) == [orjson.loads(j)] * 2 == [d, d]
    assert tickcodec.decode("ros1", []) == [] == tickcodec.decode("json", [])


@pytest.mark.parametrize("cut,what", [
    (lambda b: b[:0], "0 bytes, shorter than a tick (258 bytes and the state's name)"),
    (lambda b: b[:100], "100 bytes, shorter than a tick"),
    (lambda b: b[:tickcodec.FIXED - 1], "257 bytes, shorter than a tick"),
    (lambda b: b[:-1], "its state_name length says 6 bytes, 5 follow"),
    (lambda b: b + b"!", "its state_name length says 6 bytes, 7 follow"),
    (lambda b: b[:ipc.RECORD_SIZE] + struct.pack("<I", 2**32 - 1) + b"ACTIVE",
     "its state_name length says 4294967295 bytes, 6 follow"),
    (lambda b: b[:-6] + b"\xffCTIVE", "its state_name is not ASCII text"),
])
def test_a_bad_payload_is_named_with_what_is_wrong(cut, what):
    good = tickcodec.encode(record(3))
    with pytest.raises(tickcodec.TickDecodeError) as e:
        tickcodec.decode("ros1", [good, good, cut(good)], 10)
    assert str(e.value).startswith(f"/tdfh/tick message 12: {what}"), str(e.value)
    assert isinstance(e.value, ValueError)


def test_an_unknown_tick_encoding_is_refused():
    with pytest.raises(tickcodec.TickDecodeError, match="message encoding 'protobuf'"):
        tickcodec.decode("protobuf", [b"x"])


# ----------------------------------------------------------------------------------- the logger

def _scenario() -> list[tuple]:
    """Records with every case of the logger's checks: states (an unknown code too), drops, a
    repeat, slots skipped after a late wake, held samples, lost MCU samples (with 'link' events a
    second apart), a counter that wraps and one that restarts, a failsafe with its reason, and
    sequence numbers past 2**32 (the message's sequence is 32 bits)."""
    out = []
    sseq = 0
    for seq in range(0, 4200):
        state = 0 if seq < 100 else 1 if seq < 200 else 2 if seq < 3000 else 3 if seq < 3500 else 7
        if seq in (300, 301, 302, 1000):              # lost records
            continue
        flags = ipc.FLAG_OVERRUN if seq == 520 else 0
        if 505 <= seq < 520:                          # slots the loop skipped
            continue
        if seq in (600, 640, 2100):
            sseq += 3                                 # two MCU samples lost
        elif seq == 1500:
            sseq = 0xFFFFFFFE                         # a restart of the MCU's counters ...
        elif seq == 1502:
            sseq = (sseq + 2) & 0xFFFFFFFF            # ... that wraps to 0 and loses one sample
        elif seq == 1600:
            sseq = 7                                  # another restart
        elif seq % 7 == 0:
            pass                                      # a held sample: the counter stays
        else:
            sseq = (sseq + 1) & 0xFFFFFFFF
        if seq >= 3000:
            flags |= 3 << mcaplog.REASON_SHIFT        # the failsafe reason, by number
        out.append(record(seq, state=state, flags=flags, sseq=sseq,
                          theta=math.nan if seq == 2222 else 0.01 * seq))
        if seq == 400:
            out.append(record(seq, state=state, sseq=sseq))   # a repeat
    for seq in range(2**32 - 300, 2**32 + 300):       # far on: a drop, and 32-bit sequences that wrap
        out.append(record(seq, state=7, sseq=(seq + 5) & 0xFFFFFFFF, t_loop=5.0 + (seq - 2**32) * 1e-3))
    return out


@pytest.mark.parametrize("size", [1, 4, mcaplog.BULK_MIN, 77, 256, 5000])
@pytest.mark.parametrize("raw", [True, False])
def test_the_batch_path_writes_the_file_of_the_per_record_checks(tmp_path, monkeypatch, size, raw):
    """A quiet batch (of BULK_MIN records or more) is written in one go (``_quiet``, ``_ticks``), any
    other record by record: the file must be the one the per-record checks write, byte for byte
    (every event, every tick, the chunks), whatever the batch size, from the ring's bytes (``raw``)
    or from packed tuples."""
    monkeypatch.setattr(mcaplog.time, "time_ns", lambda: T0)
    recs = _scenario()
    chunks = [batch(recs[i:i + size], raw) for i in range(0, len(recs), size)]
    path = tmp_path / "x.mcap"                    # one path: the file names itself (an event, the summary)
    # the same batches (the Foxglove topics of a batch follow its ticks), every record checked
    ref = write_log(path, [batch(recs[i:i + size], False) for i in range(0, len(recs), size)], bulk=False)
    want = path.read_bytes()
    quiet = []
    ticks_of = McapLogger._ticks
    monkeypatch.setattr(McapLogger, "_ticks", lambda self, recs, raw, seqs: (quiet.append(len(recs)),
                                                                          ticks_of(self, recs, raw, seqs)))
    got = write_log(path, chunks)
    assert path.read_bytes() == want
    # both paths are used from BULK_MIN records on (the 5000-record batch holds every event: it goes
    # record by record, as do the small batches)
    assert (0 < sum(quiet) < len(recs)) if mcaplog.BULK_MIN <= size < 5000 else not quiet
    for k in ("messages", "events", "gaps", "missing", "skipped", "skipped_ticks", "nulls", "samples_lost"):
        assert got[k] == ref[k], k
    # three lost stretches and a repeat (-1), 15 skipped slots, 2 + 2 + 1 + 2 MCU samples
    assert (ref["gaps"], ref["missing"], ref["skipped"], ref["skipped_ticks"]) == \
        (4, 3 - 1 + 1 + 2**32 - 300 - 4200, 1, 15)
    assert ref["samples_lost"] == 7 and ref["nulls"] == 0
    assert read_ticks(path) == [expected(r) for r in recs]


def test_the_events_of_the_checks(tmp_path, monkeypatch):
    monkeypatch.setattr(mcaplog.time, "time_ns", lambda: T0)
    recs = _scenario()
    write_log(tmp_path / "x.mcap", [batch(recs[i:i + 256], True) for i in range(0, len(recs), 256)])
    ev = reader.load(tmp_path / "x.mcap").events
    kinds = [(e["kind"], e["detail"]) for e in ev]
    assert [d for k, d in kinds if k == "state"] == ["DISARMED", "ARMING", "ACTIVE", "FAILSAFE", "7"]
    assert ("failsafe", "c") in kinds
    drops = [d for k, d in kinds if k == "drop"]
    assert drops[0] == "3 record(s) missing" and drops[-1] == f"{2**32 - 300 - 4200} record(s) missing"
    assert ("overrun", "15 slot(s) skipped after a late wake") in kinds
    link = [e for e in ev if e["kind"] == "link"]
    assert len(link) >= 2 and link[-1]["detail"].endswith("(7 in the run)")


def test_lz4_chunks_go_record_by_record_to_the_same_ticks(tmp_path, monkeypatch):
    pytest.importorskip("lz4")
    monkeypatch.setattr(mcaplog.time, "time_ns", lambda: T0)
    recs = _scenario()[:3000]
    write_log(tmp_path / "lz4.mcap", [batch(recs[i:i + 256], True) for i in range(0, len(recs), 256)],
              compression="lz4")
    assert read_ticks(tmp_path / "lz4.mcap") == [expected(r) for r in recs]


def test_an_independent_ros1_decoder_reads_the_same_values(tmp_path, monkeypatch):
    """mcap-ros1-support (the mcap ecosystem's ROS 1 decoder, as Foxglove reads ``ros1``) reads
    every field of every tick with our reader's value (None where it has a NaN or an infinity)."""
    monkeypatch.setattr(mcaplog.time, "time_ns", lambda: T0)
    recs = _scenario()
    path = tmp_path / "x.mcap"
    write_log(path, [batch(recs[i:i + 256], True) for i in range(0, len(recs), 256)])
    ours = read_ticks(path)
    theirs = ros1_ticks(path)
    assert len(theirs) == len(ours) == len(recs)
    for d, m in zip(ours, theirs):
        for name in tickcodec.KEYS:
            v = getattr(m, name)
            if d[name] is None:
                assert isinstance(v, float) and not math.isfinite(v), name
            else:
                assert v == d[name] and type(v) is type(d[name]), name


def test_a_truncated_or_garbled_binary_tick_is_a_message_that_does_not_decode(tmp_path, monkeypatch):
    """A payload cut short or with a bad string length (in an intact chunk): the readers refuse
    the file naming it and what is wrong, exit 2 on the command line and no traceback; ``log
    recover`` leaves that tick out and the rest reads."""
    import contextlib
    import io
    from mcap.writer import CompressionType, Writer
    from tdfh_rt.cli import main as cli
    monkeypatch.setattr(mcaplog.time, "time_ns", lambda: T0)
    recs = [record(s, state=0 if s < 50 else 2) for s in range(300)]
    good = tmp_path / "good.mcap"
    lg = McapLogger(str(good), {"config": {}}, {"version": "test"})
    lg.consume(batch(recs, True))
    lg.close()
    for name, damage, what in (("short", lambda d: d[:200], "200 bytes, shorter than a tick"),
                               ("length", lambda d: d[:-2], "its state_name length says 6 bytes, 4 follow")):
        bad = tmp_path / f"{name}.mcap"
        with open(good, "rb") as fin, open(bad, "wb") as fout:
            rd = make_reader(fin)
            w = Writer(fout, compression=CompressionType.ZSTD)
            w.start()
            ids = {}
            for schema, channel, m in rd.iter_messages(log_time_order=False):
                if channel.id not in ids:
                    sid = w.register_schema(schema.name, schema.encoding, schema.data)
                    ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
                data = m.data
                if channel.topic == "/tdfh/tick" and m.sequence == 123:
                    data = damage(data)
                w.add_message(ids[channel.id], log_time=m.log_time, publish_time=m.publish_time,
                              sequence=m.sequence, data=data)
            for meta in rd.iter_metadata():
                w.add_metadata(meta.name, dict(meta.metadata))
            w.finish()
        with pytest.raises(reader.LogError) as e:
            reader.load(bad)
        assert str(bad) in str(e.value) and f"/tdfh/tick message 123: {what}" in str(e.value)
        for args in (("replay", bad, "--verify"), ("report", bad, "--out", tmp_path / "rep")):
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = cli.main([str(a) for a in args])
            assert rc == 2 and str(bad) in err.getvalue() and what in err.getvalue(), err.getvalue()
            assert "Traceback" not in err.getvalue() and "internal error" not in err.getvalue()
        fixed = tmp_path / f"{name}-fixed.mcap"
        out = reader.recover(bad, fixed)
        assert out["dropped_undecodable"] == 1 and out["ticks"] == len(recs) - 1
        got = reader.load(fixed).ticks
        assert [d["seq"] for d in got] == [s for s in range(300) if s != 123]
        assert got == [expected(r) for r in recs if r[0] != 123]
