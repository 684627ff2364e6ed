"""The Foxglove topics of a run: one set of topics, live (``run --foxglove``) and in the MCAP log.

Sidecar side, all of it; nothing here runs in the loop's process. ``VizTopics`` takes batches of ring
records and gives encoded messages to an ``emit(topic, log_time_ns, data)`` function; the MCAP logger
writes them and ``FoxgloveLive`` publishes the same bytes on a Foxglove WebSocket server, so one
layout serves a live run and every log. The topics and the layout are in docs/foxglove.md.
"""

from __future__ import annotations

import importlib.util
import json
import math
import operator
import sys
import time

from tdfh_rt import ipc
from tdfh_rt.sidecar.process import SidecarError

SIGNALS_TOPIC = "/tdfh/signals"
LOG_TOPIC = "/tdfh/log"
TF_TOPIC = "/tdfh/tf"
SCENE_TOPIC = "/tdfh/scene"
#: the rate of /tdfh/signals and /tdfh/tf, Hz (the log's /tdfh/tick keeps every tick)
SIGNAL_RATE_HZ = 100.0
#: /tdfh/scene is sent again after this many seconds of loop time
SCENE_EVERY_S = 1.0
#: the failsafe reason's index (tdfh_rt.states.FAILSAFE_REASONS) sits in flags bits 10-15
REASON_SHIFT = 10

# foxglove.LogLevel
INFO, WARNING, ERROR = 2, 3, 4
#: a batch of at least this many records goes through ``VizTopics`` in one go when nothing in it
#: but the signals is due; a smaller one record by record (the cheaper way for a few records)
QUIET_MIN = 32

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_POSE = {"title": "foxglove.Pose", "type": "object",
         "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"title": "foxglove.Color", "type": "object",
          "properties": {k: {"type": "number", "minimum": 0, "maximum": 1} for k in "rgba"}}

#: the signals sampled from a record, in the order of ``tdfh.Signals`` (names as in /tdfh/tick)
SIGNAL_FIELDS = ("seq", "t_loop", "t", "state", "mode", "flags", "theta", "theta_ref", "psi",
                 "psi_ref", "e_theta", "e_psi", "u_theta", "u_psi", "phi", "pulse_mr", "pulse_tr",
                 "pulse_servo")
_INTS = {"seq", "state", "mode", "flags", "pulse_mr", "pulse_tr", "pulse_servo"}


def signals_schema() -> dict:
    props = {n: {"type": "integer"} if n in _INTS else {"type": ["number", "null"]}
             for n in SIGNAL_FIELDS}
    props["state_name"] = {"type": "string"}
    for n in ("wake_us", "wake_max_us", "completion_us", "completion_max_us"):
        props[n] = {"type": "number"}
    return {"type": "object", "title": "tdfh.Signals",
            "description": "the plotted signals of one tick in every block of 'decimation' ticks "
                           "(the channel's metadata); *_max_us: the worst tick of the block",
            "properties": props}


LOG_SCHEMA = {"type": "object", "title": "foxglove.Log",
              "properties": {"timestamp": _TIME,
                             "level": {"title": "foxglove.LogLevel", "type": "integer",
                                       "minimum": 0, "maximum": 5},
                             "message": {"type": "string"}, "name": {"type": "string"},
                             "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
              "required": ["timestamp", "level", "message", "name", "file", "line"]}

_TRANSFORM = {"title": "foxglove.FrameTransform", "type": "object",
              "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                             "child_frame_id": {"type": "string"}, "translation": _VEC3,
                             "rotation": _QUAT},
              "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation",
                           "rotation"]}
TF_SCHEMA = {"type": "object", "title": "foxglove.FrameTransforms",
             "properties": {"transforms": {"type": "array", "items": _TRANSFORM}},
             "required": ["transforms"]}

_CUBE = {"title": "foxglove.CubePrimitive", "type": "object",
         "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_CYLINDER = {"title": "foxglove.CylinderPrimitive", "type": "object",
             "properties": {"pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"},
                            "top_scale": {"type": "number"}, "color": _COLOR}}
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
_ENTITY = {"title": "foxglove.SceneEntity", "type": "object",
           "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                          "lifetime": {"type": "object", "title": "duration",
                                       "properties": {"sec": {"type": "integer"},
                                                      "nsec": {"type": "integer"}}},
                          "frame_locked": {"type": "boolean"},
                          "metadata": {"type": "array", "items": {"type": "object"}},
                          **{p: {"type": "array", "items": {"type": "object"}} for p in _PRIMITIVES},
                          "cubes": {"type": "array", "items": _CUBE},
                          "cylinders": {"type": "array", "items": _CYLINDER}}}
SCENE_SCHEMA = {"type": "object", "title": "foxglove.SceneUpdate",
                "properties": {"deletions": {"type": "array", "items": {"type": "object"}},
                               "entities": {"type": "array", "items": _ENTITY}}}


def topics(decimation: int) -> dict[str, tuple[str, dict, dict]]:
    """``{topic: (schema name, JSON schema, channel metadata)}``: the same for the log and live."""
    rate = {"rate_hz": f"{SIGNAL_RATE_HZ:g}", "decimation": str(decimation)}
    return {
        SIGNALS_TOPIC: ("tdfh.Signals", signals_schema(),
                        {**rate, "sample": f"the first tick of every {decimation}; wake_max_us and "
                                           "completion_max_us: the worst of those ticks"}),
        LOG_TOPIC: ("foxglove.Log", LOG_SCHEMA, {}),
        TF_TOPIC: ("foxglove.FrameTransforms", TF_SCHEMA, rate),
        SCENE_TOPIC: ("foxglove.SceneUpdate", SCENE_SCHEMA, {"every_s": f"{SCENE_EVERY_S:g}"}),
    }


def decimation_for(period: float) -> int:
    """Ticks per /tdfh/signals message for a loop period in s (10 at 1 kHz)."""
    return max(1, round(1.0 / (period * SIGNAL_RATE_HZ)))


# ------------------------------------------------------------------------------- the bench model

#: the model's sizes, m: beam length each side of the pivot, stand height, rotor radii
ARM = 0.25
STAND = 0.3
MAIN_R = 0.12
TAIL_R = 0.07


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _quat(axis: str, angle: float) -> dict:
    s, c = math.sin(angle / 2.0), math.cos(angle / 2.0)
    return {"x": s if axis == "x" else 0.0, "y": s if axis == "y" else 0.0,
            "z": s if axis == "z" else 0.0, "w": c}


def _vec(x: float, y: float, z: float) -> dict:
    return {"x": x, "y": y, "z": z}


_IDENTITY = _quat("z", 0.0)


def _prim(kind_pos, size, rgba, orientation=None) -> dict:
    r, g, b, a = rgba
    d = {"pose": {"position": _vec(*kind_pos), "orientation": orientation or _IDENTITY},
         "size": _vec(*size), "color": {"r": r, "g": g, "b": b, "a": a}}
    return d


def _entity(ns: int, frame: str, eid: str, cubes=(), cylinders=()) -> dict:
    e = {"timestamp": _stamp(ns), "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": True, "metadata": []}
    for p in _PRIMITIVES:
        e[p] = []
    e["cubes"] = list(cubes)
    for c in cylinders:
        e["cylinders"].append({**c, "bottom_scale": 1.0, "top_scale": 1.0})
    return e


def scene(ns: int) -> dict:
    """The bench: a stand in ``world``, the beam and the main rotor (horizontal disc, front) in
    ``pitch``, the tail rotor (vertical disc, its axis along the beam's side) in ``tail``."""
    grey, blue, red = (0.5, 0.5, 0.55, 1.0), (0.2, 0.4, 0.9, 0.6), (0.9, 0.3, 0.2, 0.6)
    side = _quat("x", math.pi / 2.0)     # a cylinder's axis is z: turned onto y
    return {"deletions": [], "entities": [
        _entity(ns, "world", "stand",
                cubes=[_prim((0.0, 0.0, -STAND / 2.0), (0.04, 0.04, STAND), grey),
                       _prim((0.0, 0.0, -STAND), (0.3, 0.3, 0.02), grey)]),
        _entity(ns, "pitch", "body",
                cubes=[_prim((0.0, 0.0, 0.0), (2 * ARM, 0.03, 0.03), grey),
                       _prim((ARM, 0.0, 0.0), (0.06, 0.06, 0.06), grey)],
                cylinders=[_prim((ARM, 0.0, 0.05), (2 * MAIN_R, 2 * MAIN_R, 0.01), blue)]),
        _entity(ns, "tail", "tail_rotor",
                cubes=[_prim((0.0, 0.0, 0.0), (0.04, 0.04, 0.04), grey)],
                cylinders=[_prim((0.0, 0.04, 0.0), (2 * TAIL_R, 2 * TAIL_R, 0.01), red, side)]),
    ]}


def transforms(ns: int, theta: float, psi: float, phi: float) -> dict:
    """``world -> yaw -> pitch -> tail`` for the angles of one record (rad). Nose up is a positive
    theta, hence the negative rotation about y (x forward, z up)."""
    st = _stamp(ns)
    zero = _vec(0.0, 0.0, 0.0)
    return {"transforms": [
        {"timestamp": st, "parent_frame_id": "world", "child_frame_id": "yaw", "translation": zero,
         "rotation": _quat("z", psi)},
        {"timestamp": st, "parent_frame_id": "yaw", "child_frame_id": "pitch", "translation": zero,
         "rotation": _quat("y", -theta)},
        {"timestamp": st, "parent_frame_id": "pitch", "child_frame_id": "tail",
         "translation": _vec(-ARM, 0.0, 0.0), "rotation": _quat("x", phi)},
    ]}


_TF_TEMPLATE = (
    b'{"transforms":['
    b'{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"world","child_frame_id":"yaw",'
    b'"translation":{"x":0.0,"y":0.0,"z":0.0},"rotation":{"x":0.0,"y":0.0,"z":%b,"w":%b}},'
    b'{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"yaw","child_frame_id":"pitch",'
    b'"translation":{"x":0.0,"y":0.0,"z":0.0},"rotation":{"x":0.0,"y":%b,"z":0.0,"w":%b}},'
    b'{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"pitch","child_frame_id":"tail",'
    b'"translation":{"x":%b,"y":0.0,"z":0.0},"rotation":{"x":%b,"y":0.0,"z":0.0,"w":%b}}]}')


def _numbers(values) -> list[bytes]:
    """The JSON text of each number, as orjson writes it (a float in its shortest round-trip form,
    NaN and the infinities as null), several times faster than ``%r`` of each."""
    import orjson   # lazy: run's process imports this module (its --foxglove checks), never encodes
    return orjson.dumps(values)[1:-1].split(b",")


def transforms_json(ns: int, theta: float, psi: float, phi: float) -> bytes:
    """``transforms(...)`` encoded, from a template (a fifth of the time of json on the dict; the
    angles must be finite). Sidecar side."""
    sec, nsec = divmod(ns, 1_000_000_000)
    sin, cos = math.sin, math.cos
    a, b, c, d, e, f, g = _numbers((sin(psi / 2.0), cos(psi / 2.0), sin(-theta / 2.0),
                                    cos(-theta / 2.0), -ARM, sin(phi / 2.0), cos(phi / 2.0)))
    return _TF_TEMPLATE % (sec, nsec, a, b, sec, nsec, c, d, sec, nsec, e, f, g)


_SIGNALS_TEMPLATE = ("{" + ",".join(f'"{n}":%b' for n in SIGNAL_FIELDS)
                     + ',"state_name":"%b","wake_us":%b,"wake_max_us":%b,"completion_us":%b,'
                       '"completion_max_us":%b}').encode()
_N_SIGNALS = len(SIGNAL_FIELDS)


def _finite(v: float) -> float:
    return v if math.isfinite(v) else 0.0


# ------------------------------------------------------------------------------- the builder

class VizTopics:
    """Records in, encoded messages of ``TOPICS`` out through ``emit(topic, log_time_ns, data)``.

    Sidecar side: ``feed`` takes each batch the sidecar drains, ``note`` a sidecar note (a command
    and its answer), ``finish`` the end of the run. Log time = ``t0_ns`` + the record's ``t_loop``,
    as on ``/tdfh/tick``.
    """

    def __init__(self, emit, *, period: float, t0_ns: int, reasons=(), name: str = "tdfh-rt") -> None:
        self.emit = emit
        self.t0_ns = int(t0_ns)
        self.decimation = decimation_for(period)
        self.reasons = tuple(reasons)
        self.name = name
        self.counts = {t: 0 for t in topics(self.decimation)}
        self._idx = tuple(ipc.FIELD_INDEX[n] for n in SIGNAL_FIELDS)
        self._get = operator.itemgetter(*self._idx)
        self._names = SIGNAL_FIELDS
        self._ints = tuple(n in _INTS for n in SIGNAL_FIELDS)
        I = ipc.FIELD_INDEX
        self._get_seq, self._get_state = operator.itemgetter(I["seq"]), operator.itemgetter(I["state"])
        self._get_tloop = operator.itemgetter(I["t_loop"])
        self._get_wake = operator.itemgetter(I["wake_ns"])
        self._get_compl = operator.itemgetter(I["completion_ns"])
        self._i_seq, self._i_state, self._i_flags = I["seq"], I["state"], I["flags"]
        self._i_tloop, self._i_wake, self._i_compl = I["t_loop"], I["wake_ns"], I["completion_ns"]
        self._i_theta, self._i_psi, self._i_phi = I["theta"], I["psi"], I["phi"]
        self._bucket = None
        self._wake_max = 0
        self._compl_max = 0
        self._last = None            # the last record seen
        self._last_sent = None       # seq of the last record sent on /tdfh/signals
        self._last_seq = None
        self._last_state = None
        self._t_loop = 0.0
        self._next_scene = 0.0
        self._encode = json.JSONEncoder(separators=(",", ":"), check_circular=False,
                                        allow_nan=False).encode
        self.log(INFO, "run started", 0.0)

    def _send(self, topic: str, ns: int, obj) -> None:
        self.emit(topic, ns, self._encode(obj).encode())
        self.counts[topic] += 1

    def _ns(self, t_loop: float) -> int:
        return self.t0_ns + int(t_loop * 1e9)

    def log(self, level: int, message: str, t_loop: float) -> None:
        ns = self._ns(t_loop)
        self._send(LOG_TOPIC, ns, {"timestamp": _stamp(ns), "level": level, "message": message,
                                   "name": self.name, "file": "", "line": 0})

    def note(self, kind: str, detail: str) -> None:
        level = WARNING if "refused" in detail else INFO
        self.log(level, f"{kind}: {detail}", self._t_loop)

    def signals_dict(self, r, wake_max: int = 0, compl_max: int = 0) -> dict:
        """The ``tdfh.Signals`` message of record ``r`` (NaN as None). Sidecar side."""
        d = {}
        for name, i, is_int in zip(self._names, self._idx, self._ints):
            v = r[i]
            d[name] = v if is_int or math.isfinite(v) else None
        s = r[self._i_state]
        d["state_name"] = ipc.STATE_NAMES[s] if s < len(ipc.STATE_NAMES) else str(s)
        d["wake_us"] = r[self._i_wake] / 1000.0
        d["wake_max_us"] = max(wake_max, r[self._i_wake]) / 1000.0
        d["completion_us"] = r[self._i_compl] / 1000.0
        d["completion_max_us"] = max(compl_max, r[self._i_compl]) / 1000.0
        return d

    def signals_json(self, r, wake_max: int = 0, compl_max: int = 0) -> bytes:
        """``signals_dict`` encoded: a template filled with the numbers as orjson writes them (a
        value that is not finite as null, as ``signals_dict`` has None). Sidecar side."""
        s = r[self._i_state]
        w, c = r[self._i_wake], r[self._i_compl]
        nums = _numbers((*self._get(r), w / 1000.0, max(wake_max, w) / 1000.0,
                         c / 1000.0, max(compl_max, c) / 1000.0))
        name = ipc.STATE_NAMES[s] if s < len(ipc.STATE_NAMES) else str(s)
        return _SIGNALS_TEMPLATE % (*nums[:_N_SIGNALS], name.encode(), *nums[_N_SIGNALS:])

    def _signals(self, r) -> None:
        ns = self._ns(r[self._i_tloop])
        self.emit(SIGNALS_TOPIC, ns, self.signals_json(r, self._wake_max, self._compl_max))
        self.emit(TF_TOPIC, ns, transforms_json(ns, _finite(r[self._i_theta]),
                                                _finite(r[self._i_psi]), _finite(r[self._i_phi])))
        self.counts[SIGNALS_TOPIC] += 1
        self.counts[TF_TOPIC] += 1
        self._wake_max = self._compl_max = 0
        self._last_sent = r[self._i_seq]

    def feed(self, records) -> None:
        """A batch of records: each one's checks and messages (``_feed_each``); a batch of
        ``QUIET_MIN`` records or more in which none has anything to say but its block's signals
        (``_quiet``) in one go, with the same messages (``_feed_quiet``). Sidecar side."""
        if len(records) >= QUIET_MIN and self._quiet(records):
            self._feed_quiet(records)
        else:
            self._feed_each(records)

    def _quiet(self, records) -> bool:
        """No log line and no scene is due in ``records``: the sequence goes on without a jump, the
        state is the last one, and no record reaches the next scene's time (the tests of
        ``_feed_each``, over the whole batch)."""
        last = self._last_seq
        if last is None:
            return False
        seqs = list(map(self._get_seq, records))
        if seqs[0] != last + 1 or seqs != list(range(last + 1, last + 1 + len(seqs))):
            return False
        states = list(map(self._get_state, records))
        if states.count(self._last_state) != len(states):
            return False
        return max(map(self._get_tloop, records)) < self._next_scene

    def _feed_quiet(self, records) -> None:
        """A quiet batch (``_quiet``): the signals of each block that starts in it, with the worst
        timing of the records before it, as ``_feed_each`` gives them."""
        D = self.decimation
        n = len(records)
        first = records[0][self._i_seq]
        # consecutive records: a block starts where seq // D changes, every D records from the first
        # (the last record seen was in block self._bucket, so the first is a start if seq % D == 0)
        k = 0 if first // D != self._bucket else -first % D
        get_w, get_c = self._get_wake, self._get_compl
        pos = 0
        while pos < n:
            end = min(k, n)
            if pos < end:                   # the records of the block being filled
                part = records[pos:end]
                w, c = max(map(get_w, part)), max(map(get_c, part))
                if w > self._wake_max:
                    self._wake_max = w
                if c > self._compl_max:
                    self._compl_max = c
            if k >= n:
                break
            r = records[k]
            self._bucket = r[self._i_seq] // D
            self._signals(r)
            pos, k = k + 1, k + D
        r = records[-1]
        self._last_seq = r[self._i_seq]
        self._t_loop = r[self._i_tloop]
        self._last = r

    def _feed_each(self, records) -> None:
        D = self.decimation
        i_seq, i_state, i_tloop = self._i_seq, self._i_state, self._i_tloop
        for r in records:
            seq = r[i_seq]
            t_loop = r[i_tloop]
            if self._last_seq is not None and seq > self._last_seq + 1:
                n = seq - self._last_seq - 1
                if r[self._i_flags] & ipc.FLAG_OVERRUN:
                    self.log(WARNING, f"late wake: {n} slot(s) skipped", t_loop)
                else:
                    self.log(WARNING, f"{n} record(s) lost before tick {seq}", t_loop)
            self._last_seq = seq
            self._t_loop = t_loop
            state = r[i_state]
            if state != self._last_state:
                name = ipc.STATE_NAMES[state] if state < len(ipc.STATE_NAMES) else str(state)
                if state == ipc.STATE_FAILSAFE:
                    code = r[self._i_flags] >> REASON_SHIFT
                    why = self.reasons[code] if 0 < code < len(self.reasons) else "unknown"
                    self.log(ERROR, f"FAILSAFE: {why}", t_loop)
                else:
                    self.log(INFO, name, t_loop)
                self._last_state = state
            if t_loop >= self._next_scene:
                self._send(SCENE_TOPIC, self._ns(t_loop), scene(self._ns(t_loop)))
                self._next_scene = t_loop + SCENE_EVERY_S
            b = seq // D
            if b != self._bucket:
                self._bucket = b
                self._signals(r)
            else:
                w, c = r[self._i_wake], r[self._i_compl]
                if w > self._wake_max:
                    self._wake_max = w
                if c > self._compl_max:
                    self._compl_max = c
            self._last = r

    def finish(self) -> None:
        """The run's last record on /tdfh/signals (final state, zero command), then an end line."""
        r = self._last
        if r is not None and r[self._i_seq] != self._last_sent:
            self._signals(r)
        self.log(INFO, "run ended" + (f" in {ipc.STATE_NAMES[self._last_state]}"
                                      if self._last_state is not None and
                                      self._last_state < len(ipc.STATE_NAMES) else ""), self._t_loop)


# ------------------------------------------------------------------------------- live

#: the extra to install for --foxglove
EXTRA_HINT = "pip install -e '.[foxglove]'"
_LOOPBACK = ("127.0.0.1", "localhost", "::1")
#: how long the server stays up after the run's last record, when a client is connected (s)
LINGER_S = 0.2


def parse_endpoint(value: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); the host defaults to 127.0.0.1 (a non-loopback host is only
    ever the one named). Raises ValueError saying what is wrong. Lifecycle side."""
    text = value.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host = "127.0.0.1"
    host = host.strip("[]")
    if sep and not host:
        raise ValueError(f"'{value}' has an empty HOST (give [HOST:]PORT, e.g. 8765 or "
                         "127.0.0.1:8765)")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"'{value}' is not [HOST:]PORT with PORT 0-65535 (e.g. 8765 or "
                         "127.0.0.1:8765; 0 takes a free port)")
    if any(c.isspace() for c in host) or "/" in host:
        raise ValueError(f"'{value}': '{host}' is not a host name or address")
    return host, int(port)


def sdk_available() -> bool:
    """Is the foxglove-sdk package installed? Looks it up without importing it (a submodule's
    spec would import the package, its native library with it, into the loop's process).
    Lifecycle side."""
    try:
        spec = importlib.util.find_spec("foxglove")
    except (ImportError, ValueError):
        return False
    return spec is not None and spec.submodule_search_locations is not None


class FoxgloveLive:
    """Sidecar consumer: a Foxglove WebSocket server (foxglove-sdk) publishing ``TOPICS``.

    Built inside the sidecar process, so the server's threads never run in the loop's process.
    The SDK keeps a bounded backlog per client (``backlog`` messages, the oldest dropped): a slow or
    vanished client costs the sidecar nothing more than a full buffer, and never the loop.
    ``consume``, ``on_note`` and ``close`` are sidecar side.
    """

    name = "foxglove"

    def __init__(self, host: str, port: int, *, period: float, reasons=(), backlog: int = 1024) -> None:
        try:
            import foxglove  # lazy: foxglove (optional), only with --foxglove
        except ImportError as e:
            raise SidecarError(f"--foxglove: the foxglove-sdk package is missing ({e}): "
                               f"{EXTRA_HINT}") from None
        foxglove.set_log_level("ERROR")
        self.ctx = foxglove.Context()
        self.subscriptions = 0
        self.clients: set = set()
        live = self

        class Listener:
            def on_subscribe(self, client, channel):
                live.subscriptions += 1
                live.clients.add(getattr(client, "id", client))

            def on_unsubscribe(self, client, channel):
                pass

        try:
            self.server = foxglove.start_server(name="tdfh-rt", host=host, port=port,
                                                context=self.ctx, server_listener=Listener(),
                                                message_backlog_size=backlog)
        except Exception as e:
            raise SidecarError(f"--foxglove: cannot serve on {host}:{port}: {e}") from None
        self.host, self.port = host, int(self.server.port)
        self.url = f"ws://{host}:{self.port}"
        dec = decimation_for(period)
        self.channels = {}
        for topic, (sname, schema, meta) in topics(dec).items():
            self.channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=sname, encoding="jsonschema",
                                              data=json.dumps(schema).encode()),
                message_encoding="json", context=self.ctx, metadata=dict(meta))
        self.sent = 0
        self.viz = VizTopics(self._emit, period=period, t0_ns=time.time_ns(), reasons=reasons)
        exposed = "" if host in _LOOPBACK else (" - reachable from other machines, with no "
                                                 "authentication")
        sys.stderr.write(f"foxglove: serving {self.url}{exposed} (open it in Foxglove: Open "
                         "connection, Foxglove WebSocket)\n")
        sys.stderr.flush()

    def _emit(self, topic: str, ns: int, data: bytes) -> None:
        self.channels[topic].log(data, log_time=ns)
        self.sent += 1

    def consume(self, records) -> None:
        self.viz.feed(records)

    def on_note(self, kind: str, detail: str) -> None:
        self.viz.note(kind, detail)

    def discard(self) -> None:
        try:
            self.server.stop()
        except Exception:
            pass

    def close(self) -> dict:
        try:
            self.viz.finish()
            if self.clients:
                # the SDK sends from its own queue and has no flush: stopping at once could close a
                # client's connection before the run's last record left (seen once in a full run)
                time.sleep(LINGER_S)
        finally:
            self.server.stop()
        return {"url": self.url, "port": self.port, "messages": dict(self.viz.counts),
                "decimation": self.viz.decimation, "clients": len(self.clients),
                "subscriptions": self.subscriptions}


def consumer_spec(host: str, port: int, *, period: float, reasons) -> tuple:
    """The sidecar consumer spec of the live server. Lifecycle side."""
    return ("tdfh_rt.sidecar.foxglove:FoxgloveLive", {"host": host, "port": int(port), "period": float(period),
                                         "reasons": list(reasons)})
