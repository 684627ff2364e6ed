"""The per-tick record layout, the shared-memory ring and the command mailbox, across real processes.

Push cost (a note, not asserted): ``test_push_cost_note`` prints the median and p99 of ``push`` in
ns. On the 2-core CI machine it is about 1.5-2 us median: one ``attrgetter`` call of 37 fields (~0.7
us) and one ``pack_into`` (~0.7 us).
"""

import math
import multiprocessing
import random
import struct
import subprocess
import sys
import threading
import time

import pytest

from tdfh_rt import ipc
from tdfh_rt.ipc import Mailbox, RecordRing, RingError, TickRecord

SPEC_FIELDS = [
    ("seq", "Q"), ("t_loop", "d"), ("t", "d"), ("state", "B"), ("mode", "B"), ("flags", "H"),
    ("theta", "d"), ("psi", "d"), ("theta_ref", "d"), ("theta_ref_d", "d"), ("theta_ref_dd", "d"),
    ("psi_ref", "d"), ("psi_ref_d", "d"), ("psi_ref_dd", "d"), ("e_theta", "d"), ("e_psi", "d"),
    ("u_theta", "d"), ("u_psi", "d"), ("u_theta_raw", "d"), ("u_psi_raw", "d"),
    ("pulse_mr", "H"), ("pulse_tr", "H"), ("pulse_servo", "H"), ("phi", "d"),
    ("x0", "d"), ("x1", "d"), ("x2", "d"), ("x3", "d"), ("x4", "d"), ("x5", "d"),
    ("theta_true", "d"), ("psi_true", "d"),
    ("wake_ns", "q"), ("compute_ns", "q"), ("completion_ns", "q"), ("sample_age_ns", "q"),
    ("sample_seq", "I"),
]
MAX = {"B": 2**8 - 1, "H": 2**16 - 1, "I": 2**32 - 1, "Q": 2**64 - 1, "q": -(2**63)}


@pytest.fixture
def ring_factory():
    made = []

    def make(capacity=64):
        r = RecordRing.create(capacity=capacity)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()
        r.unlink()


@pytest.fixture
def mailbox():
    m = Mailbox.create()
    yield m
    m.close()
    m.unlink()


def distinct_record(k: int) -> TickRecord:
    """A record whose every field differs from every other field and from record k +- 1."""
    rec = TickRecord()
    for i, (name, code) in enumerate(ipc.RECORD_FIELDS):
        if code == "d":
            setattr(rec, name, (k + 1) * 1000.0 + i + 0.125 * (-1) ** i)
        else:
            setattr(rec, name, (k * 37 + i) % (MAX[code] + 1) if code != "q" else -(k * 37 + i))
    rec.seq = k
    return rec


# ------------------------------------------------------------------------------------ layout

def test_layout_is_the_specified_one():
    assert ipc.RECORD_FIELDS == SPEC_FIELDS
    assert ipc.RECORD_FORMAT == "<" + "".join(c for _, c in SPEC_FIELDS)
    assert ipc.FIELD_NAMES == tuple(n for n, _ in SPEC_FIELDS)
    # '<': standard sizes, no padding anywhere
    assert ipc.RECORD_SIZE == struct.calcsize(ipc.RECORD_FORMAT) == sum(struct.calcsize("<" + c) for _, c in SPEC_FIELDS)
    assert ipc.RECORD_SIZE == 254
    assert ipc.STATE_NAMES == ("DISARMED", "ARMING", "ACTIVE", "FAILSAFE")
    assert ipc.MODE_NAMES == ("scenario", "hold", "setpoint")
    flags = [ipc.FLAG_STALE, ipc.FLAG_INVALID, ipc.FLAG_NONFINITE, ipc.FLAG_OVERRUN, ipc.FLAG_SAT_THETA,
             ipc.FLAG_SAT_PSI, ipc.FLAG_ESTOP, ipc.FLAG_WATCHDOG]
    assert flags == [1, 2, 4, 8, 16, 32, 64, 128]
    assert ipc.flag_names(ipc.FLAG_STALE | ipc.FLAG_WATCHDOG | 1024) == ["stale", "watchdog", "bit10"]


def test_tick_record_defaults_and_slots():
    rec = TickRecord()
    assert TickRecord.__slots__ == ipc.FIELD_NAMES
    for name, code in ipc.RECORD_FIELDS:
        v = getattr(rec, name)
        if name in ("theta_true", "psi_true"):
            assert math.isnan(v)
        elif code == "d":
            assert v == 0.0 and isinstance(v, float)
        else:
            assert v == 0 and isinstance(v, int)
    with pytest.raises(AttributeError):
        rec.not_a_field = 1


# ------------------------------------------------------------------------------------ ring

def test_every_field_round_trips(ring_factory):
    ring = ring_factory(4)
    rec = TickRecord()
    for i, (name, code) in enumerate(ipc.RECORD_FIELDS):
        setattr(rec, name, MAX[code] if code != "d" else -1.5e-300 * (i + 1))
    rec.theta_true = math.nan
    rec.psi_true = math.inf
    rec.e_psi = -0.0
    expected = rec.as_dict()
    assert ring.push(rec)
    rec2 = distinct_record(7)
    assert ring.push(rec2)
    (a, b) = ring.pop_into(10)
    da = ipc.as_dict(a)
    for name in ipc.FIELD_NAMES:
        if name == "theta_true":
            assert math.isnan(da[name])
        else:
            assert da[name] == expected[name], name
    assert math.copysign(1.0, da["e_psi"]) == -1.0
    assert ipc.as_dict(b) == rec2.as_dict()
    assert ring.push(rec2)
    raw = ring.pop_bytes()
    assert len(raw) == ipc.RECORD_SIZE
    assert ipc.decode(raw) == rec2.as_dict()
    assert (ring.written, ring.read, ring.dropped, ring.pending()) == (3, 3, 0, 0)


def test_pop_into_gives_the_tuples_and_their_bytes(ring_factory):
    """The sidecar's batch: a list of the records' tuples (what every consumer iterates) that also
    carries the records' bytes as the ring held them (the MCAP logger writes those), across the
    ring's wrap; a slice is a plain list."""
    ring = ring_factory(8)
    assert ring.pop_into() == [] and ring.pop_into().raw == b""
    for k in range(6):
        assert ring.push(distinct_record(k))
    ring.pop_into(5)
    for k in range(6, 12):                       # these wrap around the 8 slots
        assert ring.push(distinct_record(k))
    b = ring.pop_into()
    assert isinstance(b, list) and isinstance(b, ipc.RecordBatch) and len(b) == 7
    assert [t[0] for t in b] == list(range(5, 12))
    assert b.raw == b"".join(ipc.RECORD_STRUCT.pack(*t) for t in b)
    assert list(ipc.RECORD_STRUCT.iter_unpack(b.raw)) == list(b)
    assert not hasattr(b[1:3], "raw") and type(b[:]) is list


def test_wrap_around_many_times_the_capacity(ring_factory):
    ring = ring_factory(16)
    rng = random.Random(3)
    sent = got = 0
    while got < 100 * ring.capacity:
        for _ in range(rng.randint(0, ring.capacity - ring.pending())):
            assert ring.push(distinct_record(sent))
            sent += 1
        batch = ring.pop_into(rng.randint(1, 20))
        for t in batch:
            assert ipc.as_dict(t) == distinct_record(got).as_dict()
            got += 1
    assert ring.written == sent and ring.read == got and ring.dropped == 0
    assert ring.pending() == sent - got


def test_full_ring_drops_and_counts(ring_factory):
    ring = ring_factory(16)
    results = [ring.push(distinct_record(i)) for i in range(20)]
    assert results == [True] * 16 + [False] * 4
    assert (ring.written, ring.dropped, ring.pending()) == (16, 4, 16)
    seqs = [t[0] for t in ring.pop_into()]
    assert seqs == list(range(16))  # the oldest are kept; the ones that did not fit are counted
    assert ring.push(distinct_record(20)) and ring.pop_into()[0][0] == 20
    assert ring.dropped == 4


def test_out_of_range_value_is_counted_as_dropped_not_raised(ring_factory):
    ring = ring_factory(4)
    rec = distinct_record(0)
    rec.pulse_mr = 70000  # does not fit 'H'
    assert ring.push(rec) is False
    assert ring.dropped == 1 and ring.pack_errors == 1 and ring.written == 0
    rec.pulse_mr = 1500
    assert ring.push(rec) and ring.pop_into()[0][ipc.FIELD_INDEX["pulse_mr"]] == 1500


def test_create_and_attach_refuse_bad_input(ring_factory, mailbox):
    with pytest.raises(ValueError, match="power of two"):
        RecordRing.create(capacity=1000)
    with pytest.raises(RingError, match="no record ring named"):
        RecordRing.attach("tdfh_no_such_ring_here")
    with pytest.raises(RingError, match="not a record ring"):
        RecordRing.attach(mailbox.name)
    ring = ring_factory(8)
    with pytest.raises(RingError, match="not a mailbox"):
        Mailbox.attach(ring.name)
    assert ipc.DEFAULT_CAPACITY >= 4000 and ipc.DEFAULT_CAPACITY & (ipc.DEFAULT_CAPACITY - 1) == 0


def drain_in_child(name, n, conn):
    """Consumer process: attach by name, pop n records, check each, send the seqs back."""
    ring = RecordRing.attach(name)
    seqs, bad = [], 0
    deadline = time.monotonic() + 30
    while len(seqs) < n and time.monotonic() < deadline:
        batch = ring.pop_into(64)
        for t in batch:
            if ipc.as_dict(t) != distinct_record(t[0]).as_dict():
                bad += 1
            seqs.append(t[0])
        if not batch:
            time.sleep(0.001)
    ring.close()
    conn.send((seqs, bad))


def test_consumer_in_another_process(ring_factory):
    ring = ring_factory(64)
    n = 20 * ring.capacity
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    p = ctx.Process(target=drain_in_child, args=(ring.name, n, child))
    p.start()
    for i in range(n):
        while ring.written - ring.read >= ring.capacity:  # the test waits; push itself never does
            time.sleep(0.0005)
        assert ring.push(distinct_record(i))
    assert parent.poll(30)
    seqs, bad = parent.recv()
    p.join(10)
    assert p.exitcode == 0
    assert seqs == list(range(n)) and bad == 0
    assert ring.dropped == 0 and ring.read == n


def test_an_attaching_process_does_not_remove_the_block(ring_factory):
    ring = ring_factory(8)
    ring.push(distinct_record(5))
    code = ("import sys; from tdfh_rt.ipc.ring import RecordRing; r = RecordRing.attach(sys.argv[1]); "
            "print(r.pop_into()[0][0]); r.close()")
    out = subprocess.run([sys.executable, "-c", code, ring.name], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "5"
    assert "leaked" not in out.stderr
    again = RecordRing.attach(ring.name)  # still there after the other process exited
    assert again.read == 1
    again.close()


def test_a_block_is_private_to_its_user_and_gone_once_its_creator_unlinks_it():
    """``ShmBlock``: created exclusively with mode 0600, attached by name at its size, its name
    removed by ``unlink`` while a mapping stays valid; a zero size, a second creation of the same
    name and a missing name are refused."""
    import os
    import stat
    from tdfh_rt.ipc.ring import ShmBlock, new_block_name
    name = new_block_name("tdfh_ring")
    a = ShmBlock(name, 4096, create=True)
    try:
        if os.path.isdir("/dev/shm"):
            assert stat.S_IMODE(os.stat(f"/dev/shm/{name}").st_mode) == 0o600
        with pytest.raises(FileExistsError):
            ShmBlock(name, 4096, create=True)
        b = ShmBlock(name)
        assert b.size == 4096 and len(b.buf) == 4096
        a.buf[:5] = b"hello"
        assert bytes(b.buf[:5]) == b"hello"
        a.unlink()
        with pytest.raises(FileNotFoundError):
            ShmBlock(name)
        b.buf[5:8] = b"abc"                     # unlinked: the mappings still work
        assert bytes(a.buf[:8]) == b"helloabc"
        b.close()
        b.close()
    finally:
        a.close()
    with pytest.raises(ValueError, match="size"):
        ShmBlock(new_block_name("tdfh_ring"), 0, create=True)


def test_push_cost_note(ring_factory):
    """Not a threshold: prints what push costs here, and checks it published every record."""
    ring = ring_factory(1024)
    rec = TickRecord()
    pc = time.perf_counter_ns
    samples = []
    for i in range(50_000):
        rec.seq = i
        t0 = pc()
        ring.push(rec)
        samples.append(pc() - t0)
        if ring.pending() > 512:
            ring.pop_bytes()
    samples.sort()
    print(f"push: median {samples[len(samples) // 2]} ns, p99 {samples[int(0.99 * len(samples))]} ns, "
          f"max {samples[-1]} ns")
    assert ring.written == 50_000 and ring.dropped == 0


# ------------------------------------------------------------------------------------ mailbox

def fake_loop_in_child(name, conn):
    """A working loop stand-in: polls every ms, reports what it got, acks by a small rule set."""
    mb = Mailbox.attach(name)
    deadline = time.monotonic() + 30
    polls_with_nothing = 0
    while time.monotonic() < deadline:
        code = mb.poll()
        if not code:
            polls_with_nothing += 1
            time.sleep(0.001)
            continue
        conn.send((code, mb.mode, mb.arg1, mb.arg2))
        if code == ipc.ARM:
            mb.ack(ipc.ACK_OK)
        elif code == ipc.DISARM:
            mb.ack(ipc.ACK_REFUSED, ipc.REFUSED_FAILSAFE_LATCHED)
        elif code == ipc.MODE:
            mb.ack(ipc.ACK_OK) if mb.mode <= ipc.MODE_SETPOINT else mb.ack(ipc.ACK_REFUSED, ipc.REFUSED_BAD_MODE)
        elif code == ipc.STOP:
            mb.ack(ipc.ACK_OK)
            break
    conn.send(("nothing", polls_with_nothing))
    mb.close()


def test_mailbox_command_and_ack_between_processes(mailbox):
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    p = ctx.Process(target=fake_loop_in_child, args=(mailbox.name, child))
    p.start()
    try:
        assert mailbox.send(ipc.ARM, timeout=20) == (True, "")
        assert parent.recv() == (ipc.ARM, 0, 0.0, 0.0)
        ok, reason = mailbox.send(ipc.DISARM, timeout=5)
        assert not ok and reason == ipc.REFUSAL_REASONS[ipc.REFUSED_FAILSAFE_LATCHED]
        assert parent.recv()[0] == ipc.DISARM
        assert mailbox.send(ipc.MODE, ipc.MODE_SETPOINT, 0.25, -0.5, timeout=5) == (True, "")
        assert parent.recv() == (ipc.MODE, ipc.MODE_SETPOINT, 0.25, -0.5)
        ok, reason = mailbox.send(ipc.MODE, 9, timeout=5)
        assert not ok and reason == "unknown mode"
        assert parent.recv()[:2] == (ipc.MODE, 9)
        assert mailbox.send(ipc.STOP, timeout=5) == (True, "")
        assert parent.recv()[0] == ipc.STOP
        tag, idle_polls = parent.recv()
        assert tag == "nothing" and idle_polls > 0  # each command was taken exactly once
    finally:
        p.join(10)
    assert p.exitcode == 0


def test_a_command_taken_but_never_acked_is_reported_as_maybe_acted_on(mailbox):
    # the loop took the command (it may have acted on it) and its tick never ended: after the
    # timeout and TAKEN_WAIT_S more, the sender says so, not "no answer" (which means never acted)
    from tdfh_rt.ipc.mailbox import NO_ACK, TAKEN_WAIT_S
    loop_side = Mailbox.attach(mailbox.name)
    answers = []
    try:
        th = threading.Thread(target=lambda: answers.append(mailbox.send(ipc.SET_GAIN, 3, 1.5,
                                                                         timeout=0.5)))
        t0 = time.monotonic()
        th.start()
        code = 0
        while not code and time.monotonic() - t0 < 0.5:
            code = loop_side.poll()
        assert code == ipc.SET_GAIN
        # a loop-side mailbox attached meanwhile (before the expiry) does not take it a second time
        again = Mailbox.attach(mailbox.name)
        try:
            assert again.poll() == 0 and time.monotonic() - t0 < 0.5
        finally:
            again.close()
        th.join(TAKEN_WAIT_S + 5)
        assert answers == [(False, NO_ACK)]
        assert time.monotonic() - t0 >= 0.5 + TAKEN_WAIT_S
        # a late ack of it is not taken for the next command's
        loop_side.ack(ipc.ACK_OK)
        assert mailbox.send(ipc.DISARM, timeout=0.05) == (False, "no answer from the loop")
    finally:
        loop_side.close()


def test_mailbox_timeout_and_a_late_ack_is_not_taken_for_the_next_command(mailbox):
    loop_side = Mailbox.attach(mailbox.name)
    try:
        assert loop_side.poll() == 0
        t0 = time.monotonic()
        assert mailbox.send(ipc.ARM, timeout=0.05) == (False, "no answer from the loop")
        assert time.monotonic() - t0 >= 0.05
        # the loop wakes up late: the command has expired, so it never reaches the loop
        assert loop_side.poll() == 0
        assert loop_side.poll() == 0
        # the next command must wait for its own ack, not take the stale one
        answers = []
        th = threading.Thread(target=lambda: answers.append(mailbox.send(ipc.DISARM, timeout=5)))
        th.start()
        deadline = time.monotonic() + 5
        code = 0
        while not code and time.monotonic() < deadline:
            code = loop_side.poll()
            time.sleep(0.001)
        assert code == ipc.DISARM
        loop_side.ack(ipc.ACK_OK)
        th.join(5)
        assert answers == [(True, "")]
        assert ipc.refusal_text(999) == "refused (reason code 999)"
    finally:
        loop_side.close()
