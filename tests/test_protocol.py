"""The wire protocol's Python codec: the shared test vectors, the CAN database, the error-detection
guarantees, property tests of the streaming decoder, and the MCU rules of the emulator's twin."""

from __future__ import annotations

import subprocess
import sys
from itertools import combinations
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge import codec as C

ROOT = Path(__file__).resolve().parents[1]
FB = ROOT / "firmware_bridge"


def records(path: Path):
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        kind, *toks = line.split(" ")
        yield kind, dict(t.split("=", 1) if "=" in t else (t, "") for t in toks)


VECTORS = list(records(FB / "vectors.txt"))
INT_FIELDS = {"flags", "seq", "t_us", "pitch", "yaw", "mr", "tr", "servo", "armed", "reserved",
              "fw_major", "fw_minor", "state", "wd_trips", "rx_bad", "rx_ok", "proto", "wd_ms",
              "pitch_cpr", "yaw_cpr", "op", "arg", "result", "token"}


def msg_fields(kv: dict) -> dict:
    return {k: (int(v) if k in INT_FIELDS else v) for k, v in kv.items()
            if k in INT_FIELDS or k == "type"}


# ----------------------------------------------------------------------------- vectors

def test_vector_file_is_up_to_date():
    r = subprocess.run([sys.executable, str(FB / "make_vectors.py"), "--check"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr


def test_vectors_crc_and_cobs():
    n = 0
    for kind, kv in VECTORS:
        if kind == "crc":
            assert C.crc32c(bytes.fromhex(kv["data"])) == int(kv["crc"], 16)
            n += 1
        elif kind == "cobs":
            data, wire = bytes.fromhex(kv["data"]), bytes.fromhex(kv["wire"])
            assert bytes(C.cobs_encode(data)) == wire
            assert bytes(C.cobs_decode(wire[:-1])) == data
            n += 1
    assert C.crc32c(b"123456789") == 0xE3069283   # the published check value of CRC-32C
    assert n >= 10


def test_vectors_frames_both_ways():
    seen = set()
    for kind, kv in VECTORS:
        if kind != "frame":
            continue
        f = msg_fields(kv)
        wire = bytes.fromhex(kv["wire"])
        assert bytes(C.frame(C.payload_of(f))) == wire, kv["name"]
        got = C.decode_frame(wire)
        assert got == {**f, **({"reserved": f.get("reserved", 0)} if f["type"] == "COMMAND" else {})}
        assert len(wire) == C.FRAME_LEN[C.check_frame(wire[:-1])[0]]
        seen.add(f["type"])
    assert seen == set(C.TYPE_NAMES.values())


def test_vectors_fast_encoders_match_the_generic_path():
    for kind, kv in VECTORS:
        if kind == "frame" and kv["type"] == "SENSOR":
            f = msg_fields(kv)
            assert (bytes(C.encode_sensor(f["seq"], f["t_us"], f["pitch"], f["yaw"], f["flags"]))
                    == bytes.fromhex(kv["wire"]))
        if kind == "frame" and kv["type"] == "COMMAND" and "reserved" not in kv:
            f = msg_fields(kv)
            assert (bytes(C.encode_command(f["seq"], f["mr"], f["tr"], f["servo"], bool(f["armed"])))
                    == bytes.fromhex(kv["wire"]))
            assert (bytes(ENC.encode(f["seq"], f["mr"], f["tr"], f["servo"], bool(f["armed"])))
                    == bytes.fromhex(kv["wire"]))


ENC = C.CommandEncoder()


@given(seq=st.integers(0, 0x1FFFF), mr=st.integers(0, 0xFFFF) | st.sampled_from([0, 256, 512, 65280]),
       tr=st.integers(0, 0xFFFF) | st.sampled_from([0, 256, 512]), servo=st.integers(-100, 5000),
       armed=st.booleans())
@settings(max_examples=500, deadline=None)
def test_the_daemons_command_encoder_writes_the_same_bytes_into_its_own_buffers(seq, mr, tr, servo, armed):
    """The preallocated encoder of the 1 kHz write: byte for byte what ``encode_command`` and
    ``can_command`` give (zero bytes anywhere included), always in the same two buffers."""
    frame = ENC.encode(seq, mr, tr, servo, armed)
    assert frame is ENC.frame and bytes(frame) == bytes(C.encode_command(seq, mr, tr, servo, armed))
    f = C.decode_frame(bytes(frame))
    assert (f["seq"], f["mr"], f["tr"], f["servo"], f["armed"]) == (
        seq & 0xFFFF, mr, tr, min(max(servo, 0), 0xFFF), int(armed))
    data = ENC.encode_can(seq, mr, tr, servo, armed)
    assert data is ENC.can_data and bytes(data) == C.can_command(seq, mr, tr, servo, armed)


def test_vectors_bad_frames_are_refused_for_the_stated_reason():
    bad = [(kv["name"], bytes.fromhex(kv["wire"]), kv["reason"]) for k, kv in VECTORS if k == "bad"]
    assert len(bad) >= 8
    for name, wire, reason in bad:
        assert C.check_frame(wire) == reason, name
        with pytest.raises(ValueError):
            C.decode_frame(wire)


def test_vectors_streams():
    n = 0
    for kind, kv in VECTORS:
        if kind != "stream":
            continue
        types = []
        d = C.Decoder({t: (lambda p: types.append(C.TYPE_NAMES[p[0]])) for t in C.PAYLOAD_LEN})
        data = bytes.fromhex(kv["wire"])
        # fed one byte at a time, like the MCU's UART interrupt, and in one piece: the same counts
        for chunks in ([data], [data[i:i + 1] for i in range(len(data))]):
            types.clear()
            d = C.Decoder({t: (lambda p: types.append(C.TYPE_NAMES[p[0]])) for t in C.PAYLOAD_LEN})
            for c in chunks:
                d.feed(c)
            assert (d.frames, d.bad, d.discarded, d.salvaged) == (
                int(kv["frames"]), int(kv["bad"]), int(kv["discarded"]), int(kv["salvaged"])), kv["name"]
            assert (",".join(types) or "-") == kv["types"], kv["name"]
        n += 1
    assert n >= 6


def test_vectors_can():
    n = 0
    for kind, kv in VECTORS:
        if kind == "can":
            f = msg_fields(kv)
            cid, data = C.can_of_payload(C.payload_of(f))
            assert cid == int(kv["id"]) and data.hex() == kv["data"]
            assert C.fields(C.payload_of_can(cid, bytes.fromhex(kv["data"]))) == {
                **f, **({"reserved": 0} if f["type"] == "COMMAND" else {})}
            assert C.payload_of_can(cid, bytes.fromhex(kv["data"])[:-1]) is None
            n += 1
        elif kind == "cansensor":
            f = msg_fields(kv)
            counts, meta = C.can_sensor(f["seq"], f["t_us"], f["pitch"], f["yaw"], f["flags"])
            assert counts.hex() == kv["counts"] and meta.hex() == kv["meta"]
            assert meta[7] == C.pair_check(counts, meta[:7])
            n += 1
    assert n >= 10


# ----------------------------------------------------------------------------- CAN database

@pytest.fixture(scope="module")
def dbc():
    cantools = pytest.importorskip("cantools")
    return cantools.database.load_file(str(FB / "tdfh.dbc"))


def test_dbc_ids_and_lengths_match_the_codec(dbc):
    ids = {m.frame_id: m for m in dbc.messages}
    assert set(ids) == set(C.CAN_DLC)
    for cid, dlc in C.CAN_DLC.items():
        assert ids[cid].length == dlc and not ids[cid].is_extended_frame
    assert ids[C.CAN_CMD].cycle_time == 1 and ids[C.CAN_STATUS].cycle_time == 100


@given(seq=st.integers(0, 0xFFFF), mr=st.integers(0, 0xFFFF), tr=st.integers(0, 0xFFFF),
       servo=st.integers(0, 0xFFF), armed=st.booleans())
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_dbc_command_both_ways(dbc, seq, mr, tr, servo, armed):
    data = C.can_command(seq, mr, tr, servo, armed)
    assert data == C.payload_of({"type": "COMMAND", "seq": seq, "mr": mr, "tr": tr, "servo": servo,
                                 "armed": int(armed)})[1:]
    d = dbc.decode_message(C.CAN_CMD, data)
    assert (d["seq"], d["mr_us"], d["tr_us"], d["servo_us"], d["armed"], d["reserved"]) == (
        seq, mr, tr, servo, int(armed), 0)
    enc = dbc.encode_message(C.CAN_CMD, {"seq": seq, "mr_us": mr, "tr_us": tr, "servo_us": servo,
                                         "armed": int(armed), "reserved": 0})
    assert enc == data


@given(seq=st.integers(0, 0xFFFF), t_us=st.integers(0, 0xFFFFFFFF),
       pitch=st.integers(-2**31, 2**31 - 1), yaw=st.integers(-2**31, 2**31 - 1), flags=st.integers(0, 0x7F))
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_dbc_sensor_both_ways(dbc, seq, t_us, pitch, yaw, flags):
    counts, meta = C.can_sensor(seq, t_us, pitch, yaw, flags)
    a = dbc.decode_message(C.CAN_COUNTS, counts)
    assert (a["pitch_counts"], a["yaw_counts"]) == (pitch, yaw)
    b = dbc.decode_message(C.CAN_META, meta)
    bits = ("enc_fault", "estop", "watchdog", "armed", "calib", "link", "arm_refused", "flag7")
    assert (b["seq"], b["t_us"]) == (seq, t_us)
    assert sum(b[n] << i for i, n in enumerate(bits)) == flags
    # cantools encodes, the codec checks the pair and reads the fields
    c2 = dbc.encode_message(C.CAN_COUNTS, {"pitch_counts": pitch, "yaw_counts": yaw})
    m7 = dbc.encode_message(C.CAN_META, {"seq": seq, "t_us": t_us, "pair_check": 0,
                                         **{n: (flags >> i) & 1 for i, n in enumerate(bits)}})[:7]
    assert c2 == counts and m7 + bytes((C.pair_check(c2, m7),)) == meta


def test_dbc_other_messages_both_ways(dbc):
    cases = [
        (C.status_payload(1, 0, C.S_LINK | C.S_ARMED, 3, 17, 60000),
         {"fw_major": 1, "fw_minor": 0, "wd_latched": 0, "estop_input": 0, "estop_latched": 0,
          "armed": 1, "calib": 0, "link": 1, "enc_fault": 0, "state7": 0, "wd_trips": 3, "rx_bad": 17,
          "rx_ok": 60000}),
        (C.hello_payload(1, 50, 4096, 100000), {"proto": 1, "wd_ms": 50, "pitch_cpr": 4096,
                                                "yaw_cpr": 100000}),
        (C.hello_req_payload(1), {"proto": 1}),
        (C.calib_payload(C.CAL_ENTER, C.CAL_MAGIC), {"op": 1, "magic": C.CAL_MAGIC}),
        (C.calib_payload(C.CAL_CONFIRM, 0xDEADBEEF), {"op": 2, "token": 0xDEADBEEF}),
        (C.calib_payload(C.CAL_PULSE, C.calib_pulse_arg(2000, 1900)), {"op": 3, "mr_us": 2000,
                                                                       "tr_us": 1900}),
        (C.calib_ack_payload(2, 4, 0, 0x1234), {"op": 2, "result": 4, "state": 0, "token": 0x1234}),
    ]
    for payload, sig in cases:
        cid, data = C.can_of_payload(payload)
        assert dbc.encode_message(cid, sig, strict=False) == data, sig
        dec = dbc.decode_message(cid, data, decode_choices=False)
        assert {k: dec[k] for k in sig} == sig
        assert C.payload_of_can(cid, dbc.encode_message(cid, sig, strict=False)) == payload


# ----------------------------------------------------------------------------- detection guarantees

@pytest.mark.parametrize("nbytes", sorted({n + C.CRC_LEN for n in C.PAYLOAD_LEN.values()}))
def test_crc32c_detects_every_error_of_up_to_7_bits_at_our_frame_lengths(nbytes):
    """CRC-32C has an even number of terms, so it detects every odd number of bit errors; no two
    pairs of bit syndromes collide (weight 4) and no two disjoint triples do (weight 6): Hamming
    distance 8 for every frame of the protocol (payload + CRC, up to 160 bits)."""
    nbits = nbytes * 8
    zero = C.crc32c(bytes(nbytes))
    syn = []
    for i in range(nbits):
        b = bytearray(nbytes)
        b[i // 8] |= 1 << (i % 8)
        syn.append(C.crc32c(bytes(b)) ^ zero)
    assert 0 not in syn and len(set(syn)) == nbits                 # weights 1 and 2
    pairs = [syn[a] ^ syn[b] for a, b in combinations(range(nbits), 2)]
    assert len(set(pairs)) == len(pairs)                           # weight 4
    triples = {}
    for a, b, c in combinations(range(nbits), 3):                  # weight 6
        x = syn[a] ^ syn[b] ^ syn[c]
        assert x not in triples, (a, b, c, triples.get(x))
        triples[x] = (a, b, c)
    assert bin(0x1EDC6F41).count("1") % 2 == 1                     # + x^32: even number of terms


PAYLOADS = st.one_of(
    st.builds(lambda *a: C.SENSOR_S.pack(C.SENSOR, *a), st.integers(0, 255), st.integers(0, 0xFFFF),
              st.integers(0, 0xFFFFFFFF), st.integers(-2**31, 2**31 - 1), st.integers(-2**31, 2**31 - 1)),
    st.builds(lambda *a: C.COMMAND_S.pack(C.COMMAND, *a), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF),
              st.integers(0, 0xFFFF), st.integers(0, 0xFFFF)),
    st.builds(C.status_payload, *[st.integers(0, 255)] * 4, st.integers(0, 0xFFFF), st.integers(0, 0xFFFF)),
    st.builds(C.hello_payload, st.integers(0, 255), st.integers(0, 255), st.integers(0, 2**24 - 1),
              st.integers(0, 2**24 - 1)),
    st.builds(C.hello_req_payload, st.integers(0, 255)),
    st.builds(C.calib_payload, st.integers(0, 255), st.integers(0, 0xFFFFFFFF)),
    st.builds(C.calib_ack_payload, *[st.integers(0, 255)] * 3, st.integers(0, 0xFFFFFFFF)),
)


def accepted(stream: bytes) -> list[bytes]:
    out = []
    d = C.Decoder({t: (lambda p: out.append(bytes(p))) for t in C.PAYLOAD_LEN})
    d.feed(stream)
    return out, d


@given(st.binary(max_size=600))
@settings(max_examples=400, deadline=None)
def test_random_bytes_never_raise_and_yield_only_frames_present_in_them(data):
    out, d = accepted(data)
    for p in out:
        assert bytes(C.frame(p)) in data + b"\0"
    assert d.frames == len(out) and d.discarded <= len(data)


@given(st.lists(PAYLOADS, min_size=1, max_size=6), st.data())
@settings(max_examples=400, deadline=None)
def test_up_to_7_flipped_bits_in_a_frame_are_always_detected(payloads, data):
    p = data.draw(st.sampled_from(payloads))
    body = bytearray(bytes(p) + C.CRC_S.pack(C.crc32c(p)))
    k = data.draw(st.integers(1, 7))
    for bit in data.draw(st.lists(st.integers(0, len(body) * 8 - 1), min_size=k, max_size=k,
                                  unique=True)):
        body[bit // 8] ^= 1 << (bit % 8)
    out, d = accepted(bytes(C.cobs_encode(bytes(body))))
    assert out == [] and d.bad == 1


MUTATION = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(0, 7)),
    st.tuples(st.just("set"), st.integers(0, 10_000), st.integers(0, 255)),
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, 10_000), st.integers(1, 8)),
    st.tuples(st.just("swap"), st.integers(0, 10_000), st.integers(0, 10_000)),
)


def mutate(stream: bytes, ops) -> bytes:
    b = bytearray(stream)
    for op, i, arg in ops:
        if not b:
            break
        i %= len(b)
        if op == "flip":
            b[i] ^= 1 << arg
        elif op == "set":
            b[i] = arg
        elif op == "insert":
            b[i:i] = arg
        elif op == "delete":
            del b[i:i + arg]
        else:
            j = arg % len(b)
            b[i], b[j] = b[j], b[i]
    return bytes(b)


@given(st.lists(PAYLOADS, min_size=1, max_size=8), st.lists(MUTATION, min_size=1, max_size=6))
@settings(max_examples=600, deadline=None)
def test_mutated_streams_never_raise_and_no_corrupted_frame_is_accepted(payloads, ops):
    stream = b"".join(bytes(C.frame(p)) for p in payloads)
    bad = mutate(stream, ops)
    out, d = accepted(bad)
    originals = [bytes(p) for p in payloads]
    for p in out:
        assert p in originals          # every accepted frame is one that was sent, unchanged
    # and in the order it was sent
    it = iter(originals)
    assert all(any(p == q for q in it) for p in out)
    # fed in random pieces: the same frames
    out2 = []
    d2 = C.Decoder({t: (lambda p: out2.append(bytes(p))) for t in C.PAYLOAD_LEN})
    for i in range(0, len(bad), 5):
        d2.feed(bad[i:i + 5])
    assert out2 == out


@given(st.lists(PAYLOADS, min_size=1, max_size=8), st.binary(min_size=1, max_size=40))
@settings(max_examples=300, deadline=None)
def test_garbage_in_front_costs_at_most_the_first_frame(payloads, garbage):
    stream = garbage + b"".join(bytes(C.frame(p)) for p in payloads)
    out, d = accepted(stream)
    want = [bytes(p) for p in payloads]
    assert out == want or out == want[1:]
    if 0 in garbage:
        assert out == want


def test_decoder_counts_and_resyncs():
    good = bytes(C.encode_sensor(1, 1000, 2, 3, 0))
    out, d = accepted(b"\x13\x37" * 40 + good + good[:7] + b"\0" + good)
    assert len(out) == 2 and d.bad >= 1 and d.discarded >= 80
    c = d.counters()
    assert c["frames"] == 2 and c["by_type"] == {"SENSOR": 2} and c["bad"] == d.bad


def test_sequence_and_time_widths_wrap_on_the_wire():
    f = C.decode_frame(C.encode_sensor(65536 + 5, 2**32 + 7, 2**31, -2**31 - 1, 0))
    assert f["seq"] == 5 and f["t_us"] == 7 and f["pitch"] == -2**31 and f["yaw"] == 2**31 - 1


def test_command_servo_is_clamped_to_its_12_bits():
    f = C.decode_frame(C.encode_command(1, 800, 800, 5000, True))
    assert f["servo"] == 4095 and f["armed"] == 1 and f["reserved"] == 0
    assert C.decode_frame(C.encode_command(1, 800, 800, -3, False))["servo"] == 0


def test_frame_lengths_and_the_serial_rate():
    assert C.FRAME_LEN[C.SENSOR] == 22 and C.FRAME_LEN[C.COMMAND] == 15
    bits_per_ms = C.FRAME_LEN[C.SENSOR] * 10 + C.FRAME_LEN[C.STATUS] * 10 / 100
    assert bits_per_ms * 1000 / 460800 < 0.5      # under half of the slowest allowed rate


# ----------------------------------------------------------------------------- the MCU's rules

def scenarios(path: Path):
    cur = None
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        kind, *toks = line.split(" ")
        kv = dict(t.split("=", 1) if "=" in t else (t, "") for t in toks)
        if kind == "scenario":
            cur = (toks[0], {k: int(v) for k, v in kv.items() if v}, [])
        elif kind == "end":
            yield cur
            cur = None
        else:
            cur[2].append((kind, kv))


SCENARIOS = list(scenarios(FB / "mcu_scenarios.txt"))


@pytest.fixture(scope="module")
def core():
    """The C core through ctypes (hil/mcu_core.py), built on demand; skipped without gcc and make."""
    from hil import mcu_core
    from hil.fwbuild import FirmwareBuildError
    try:
        mcu_core.load()
    except FirmwareBuildError as e:
        pytest.skip(str(e))
    return mcu_core


@pytest.mark.parametrize("name,cfg,steps", SCENARIOS, ids=[s[0] for s in SCENARIOS])
def test_the_ctypes_binding_of_the_c_core_follows_the_shared_scenarios(core, name, cfg, steps):
    """The same behaviour file as the C test (make test), through the emulator's binding: its
    structs, its message packing and its reading of the outputs and counters."""
    m = core.McuCore(**cfg)
    reply = status = None
    last_ack = last_hello = None
    last_cmd = None
    seq = 0
    for kind, kv in steps:
        if kind == "cmd":
            last_cmd = C.COMMAND_S.pack(C.COMMAND, seq, int(kv["mr"]), int(kv["tr"]),
                                        int(kv["servo"]) | (C.CMD_ARMED if int(kv["armed"]) else 0)
                                        | (int(kv.get("reserved", 0)) << 13))
            seq += 1
            reply = m.on_payload(last_cmd)
        elif kind == "cal":
            arg = kv.get("arg", "0")
            arg = C.fields(last_ack)["token"] if arg == "token" else int(arg)
            reply = m.on_payload(C.calib_payload(int(kv["op"]), arg))
        elif kind == "hello_req":
            reply = m.on_payload(C.hello_req_payload())
        elif kind == "bad":
            m.on_bad_frame()
        elif kind == "tick":
            for _ in range(int(kv.get("n", 1))):
                if int(kv.get("feed", 0)):
                    m.on_payload(last_cmd)
                m.tick(int(kv.get("pitch", 0)), int(kv.get("yaw", 0)), bool(int(kv.get("estop", 0))),
                       bool(int(kv.get("hwfault", 0))))
                status = m.status()
                assert 800 <= m.out_mr <= 2000 and 800 <= m.out_tr <= 2000 and 500 <= m.out_servo <= 2500
        elif kind == "expect":
            got = {"mr": m.out_mr, "tr": m.out_tr, "servo": m.out_servo, "flags": m.flags, "seq": m.seq,
                   "wd_trips": m.wd_trips, "rx_ok": m.rx_ok, "rx_bad": m.rx_bad, "cal_state": m.cal_state,
                   "status": int(status is not None),
                   "reply": C.TYPE_NAMES[reply[0]] if reply else "none"}
            if last_ack:
                a = C.fields(last_ack)
                got.update(result=a["result"], token_nonzero=int(a["token"] != 0))
            if last_hello:
                h = C.fields(last_hello)
                got.update(proto=h["proto"], wd_ms=h["wd_ms"], pitch_cpr=h["pitch_cpr"])
            for k, v in kv.items():
                want = v if k == "reply" else int(v)
                assert got[k] == want, f"{name}: {k} = {got[k]}, want {want}"
            continue
        if reply is not None:
            if reply[0] == C.CALIB_ACK:
                last_ack = reply
            elif reply[0] == C.HELLO:
                last_hello = reply


def test_mcu_status_and_hello_payloads(core):
    m = core.McuCore(wd_ms=50, pitch_cpr=2048)
    assert C.fields(m.hello()) == {"type": "HELLO", "proto": C.PROTOCOL_VERSION, "wd_ms": 50,
                                   "pitch_cpr": 2048, "yaw_cpr": 4096}
    assert C.fields(core.McuCore(proto=2).hello())["proto"] == 2    # an MCU of another version
    m.on_bad_frame()
    for _ in range(100):
        m.tick(0, 0)
    s = C.fields(m.status())
    assert (s["fw_major"], s["fw_minor"]) == C.FW_VERSION and s["rx_bad"] == 1
    assert m.on_payload(C.hello_req_payload()) == m.hello() and m.on_payload(b"\x02\x00") is None
    assert m.rx_bad == 2         # a payload the C unpacker refuses counts as a bad frame


def test_the_ctypes_mirror_matches_the_c_layout_and_a_change_is_refused(core, monkeypatch):
    import ctypes
    lib = core.load()
    for name, mirror in core.MIRRORS.items():
        assert lib.tdfh_layout_sizeof(name.encode()) == ctypes.sizeof(mirror) > 0
    assert set(core.layout(core.McuState)) >= {"cfg.wd_ms", "out.servo_us", "rng", "wd_trips"}

    class Shifted(ctypes.Structure):     # the header gained a field the mirror does not have
        _fields_ = [(n, t) for n, t in core.McuState._fields_ if n != "boot"]
    monkeypatch.setitem(core.MIRRORS, "tdfh_mcu_t", Shifted)
    with pytest.raises(core.FirmwareBuildError, match=r"tdfh_mcu_t\)? .*hil/mcu_core.py"):
        core.check_layout(lib)


def test_a_missing_build_names_the_command(tmp_path, monkeypatch):
    from hil.fwbuild import FirmwareBuildError, ensure_built
    monkeypatch.setenv("PATH", str(tmp_path))           # no gcc, no make
    with pytest.raises(FirmwareBuildError, match="gcc or make is missing .* then build it with: "
                       "make -C firmware_bridge/firmware libmcu"):
        ensure_built("libmcu", tmp_path / "libtdfh_mcu.so", [FB / "firmware" / "tdfh_mcu.c"],
                     "the MCU core library")
