"""The Foxglove topics built from records (tdfh_rt.sidecar.foxglove): decimation, the block's worst timing, the
state and failsafe lines, lost records, the run's last record, the bench's transforms, and the
--foxglove value."""

import json
import math

import pytest

from tdfh_rt import ipc
from tdfh_rt.sidecar import foxglove as viz


def rec(seq, state=ipc.STATE_ACTIVE, flags=0, wake_ns=1000, completion_ns=20000, **kw):
    d = {n: 0 for n in ipc.FIELD_NAMES}
    d.update(seq=seq, t_loop=seq * 0.001, state=state, flags=flags, wake_ns=wake_ns,
             completion_ns=completion_ns, theta=0.1, psi=-0.2, phi=0.3, theta_true=math.nan)
    d.update(kw)
    return tuple(d[n] for n in ipc.FIELD_NAMES)


def built(records, reasons=("", "operator stop", "stale sample")):
    out = []
    v = viz.VizTopics(lambda topic, ns, data: out.append((topic, ns, json.loads(data))),
                      period=0.001, t0_ns=10**18, reasons=reasons)
    v.feed(records)
    v.finish()
    return v, out


def of(out, topic):
    return [m for t, _, m in out if t == topic]


def test_one_signal_message_per_ten_ticks_with_the_worst_timing_of_the_ten():
    recs = [rec(s, wake_ns=5000 if s == 13 else 1000, completion_ns=90000 if s == 17 else 20000)
            for s in range(35)]
    v, out = built(recs)
    sig = of(out, viz.SIGNALS_TOPIC)
    assert [m["seq"] for m in sig] == [0, 10, 20, 30, 34]      # and the run's last record
    # the message at 20 carries the worst of ticks 10-19 (the block it closes) and its own tick
    assert sig[2]["wake_max_us"] == 5.0 and sig[2]["completion_max_us"] == 90.0
    assert sig[2]["wake_us"] == 1.0 and sig[1]["wake_max_us"] == 1.0
    assert sig[0]["theta"] == 0.1 and sig[0]["state_name"] == "ACTIVE"
    assert len(of(out, viz.TF_TOPIC)) == len(sig) and v.decimation == 10
    assert of(out, viz.SCENE_TOPIC)                               # the bench at the start


def test_states_failsafe_reason_and_lost_records_as_log_lines():
    recs = [rec(0, state=ipc.STATE_ARMING), rec(1, state=ipc.STATE_ACTIVE), rec(2),
            rec(6), rec(7, flags=ipc.FLAG_OVERRUN), rec(12, flags=ipc.FLAG_OVERRUN),
            rec(13, state=ipc.STATE_FAILSAFE, flags=2 << viz.REASON_SHIFT)]
    _, out = built(recs)
    lines = [(m["level"], m["message"]) for m in of(out, viz.LOG_TOPIC)]
    assert (viz.INFO, "ARMING") in lines and (viz.INFO, "ACTIVE") in lines
    assert (viz.WARNING, "3 record(s) lost before tick 6") in lines
    assert (viz.WARNING, "late wake: 4 slot(s) skipped") in lines
    assert (viz.ERROR, "FAILSAFE: stale sample") in lines
    assert lines[-1] == (viz.INFO, "run ended in FAILSAFE")


def test_nan_is_null_and_the_transforms_follow_the_angles():
    _, out = built([rec(0, theta=math.nan, psi=0.5, phi=-0.4)])
    sig = of(out, viz.SIGNALS_TOPIC)[0]
    assert sig["theta"] is None
    tf = of(out, viz.TF_TOPIC)[0]["transforms"]
    yaw, pitch, tail = (t["rotation"] for t in tf)
    assert yaw["z"] == pytest.approx(math.sin(0.25)) and yaw["w"] == pytest.approx(math.cos(0.25))
    assert pitch == {"x": 0.0, "y": -0.0, "z": 0.0, "w": 1.0}       # NaN theta: drawn level
    assert tail["x"] == pytest.approx(math.sin(-0.2))
    assert tf[2]["translation"]["x"] == -viz.ARM


def test_the_same_topics_and_schemas_for_the_log_and_live():
    t = viz.topics(10)
    assert {k: v[0] for k, v in t.items()} == {
        "/tdfh/signals": "tdfh.Signals", "/tdfh/log": "foxglove.Log",
        "/tdfh/tf": "foxglove.FrameTransforms", "/tdfh/scene": "foxglove.SceneUpdate"}
    assert t["/tdfh/signals"][2]["decimation"] == "10" and t["/tdfh/signals"][2]["rate_hz"] == "100"
    assert all(s["type"] == "object" for _, s, _ in t.values())
    assert set(viz.signals_schema()["properties"]) >= {"theta", "theta_ref", "wake_max_us", "state_name"}


@pytest.mark.parametrize("value,expected", [("8765", ("127.0.0.1", 8765)),
                                            ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                            ("[::1]:8765", ("::1", 8765)), ("0", ("127.0.0.1", 0))])
def test_endpoint_default_host_is_loopback(value, expected):
    assert viz.parse_endpoint(value) == expected


@pytest.mark.parametrize("value", ["", "abc", "host:", ":1", "1:2:x", "70000", "a b:1", "-1"])
def test_bad_endpoint_says_what_is_wrong(value):
    with pytest.raises(ValueError, match="HOST|PORT|host"):
        viz.parse_endpoint(value)


def test_the_template_encoders_give_what_json_gives_on_the_dicts():
    v = viz.VizTopics(lambda *a: None, period=0.001, t0_ns=0)
    for r in (rec(7, theta=0.123456789012, psi=-1e-7, phi=2.5e-12, t_loop=1234.5678901),
              rec(8, state=ipc.STATE_FAILSAFE, flags=0xFFFF, theta=-0.0, u_theta=1e300)):
        assert json.loads(v.signals_json(r, 5000, 7)) == v.signals_dict(r, 5000, 7)
    nan = rec(9, psi=math.nan, u_psi=math.inf)
    assert json.loads(v.signals_json(nan)) == v.signals_dict(nan)
    assert json.loads(v.signals_json(nan))["psi"] is None
    for ns, th, ps, ph in ((0, 0.0, 0.0, 0.0), (1_765_000_000_123_456_789, 0.7, -3.1, 0.6)):
        assert json.loads(viz.transforms_json(ns, th, ps, ph)) == \
            json.loads(json.dumps(viz.transforms(ns, th, ps, ph)))


def _viz_scenario():
    """Records with every case of ``feed``: long quiet stretches across blocks and scene times,
    states (a failsafe with its reason), lost records, slots skipped after a late wake, a repeat,
    NaN angles, and timings that vary from tick to tick."""
    import random
    rnd = random.Random(11)
    out = []
    for s in range(0, 5200):
        if s in (700, 701, 1995) or 3000 <= s < 3004:       # lost, and skipped after a late wake
            continue
        state = ipc.STATE_ARMING if s < 150 else ipc.STATE_ACTIVE if s < 4000 else ipc.STATE_FAILSAFE
        flags = (ipc.FLAG_OVERRUN if s == 3004 else 0) | ((2 << viz.REASON_SHIFT) if s >= 4000 else 0)
        out.append(rec(s, state=state, flags=flags, wake_ns=rnd.randint(0, 90000),
                       completion_ns=rnd.randint(10000, 200000), theta=math.nan if s == 2500 else 0.001 * s,
                       phi=rnd.random()))
        if s == 1200:
            out.append(out[-1])                               # a repeat
    return out


@pytest.mark.parametrize("size", [1, 5, viz.QUIET_MIN, 33, 100, 256, 1000])
def test_a_quiet_batch_gives_the_messages_of_record_by_record(monkeypatch, size):
    """``feed`` takes a batch in which nothing but the signals is due in one go: every message
    (topic, time, bytes), in order, is the one the record-by-record path gives, whatever the batch
    size, with notes between the batches."""
    recs = _viz_scenario()
    quiet_min = viz.QUIET_MIN

    def run():
        out = []
        v = viz.VizTopics(lambda topic, ns, data: out.append((topic, ns, data)), period=0.001,
                          t0_ns=10**18, reasons=("", "operator stop", "stale sample"))
        for k, i in enumerate(range(0, len(recs), size)):
            v.feed(recs[i:i + size])
            if k % 7 == 3:
                v.note("ctl", f"note {k}")
        v.finish()
        return out, v.counts

    quiet = []
    monkeypatch.setattr(viz.VizTopics, "_feed_quiet",
                        lambda self, r, f=viz.VizTopics._feed_quiet: (quiet.append(len(r)), f(self, r)))
    got = run()
    monkeypatch.setattr(viz, "QUIET_MIN", 10**9)          # every record by record
    want = run()
    assert got == want
    assert len(of([(t, n, json.loads(d)) for t, n, d in got[0]], viz.SIGNALS_TOPIC)) > 500
    # most records go in one go from QUIET_MIN on (a batch with an event, or a scene, goes one by one)
    assert (sum(quiet) > 0) == (size >= quiet_min) and sum(quiet) < len(recs)
