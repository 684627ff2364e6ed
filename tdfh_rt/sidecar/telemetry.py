"""MAVLink 2 telemetry and the signed command channel, a sidecar consumer (never in the loop's
process): ``MavlinkTelemetry`` sends HEARTBEAT, ATTITUDE, NAMED_VALUE_FLOAT, SYS_STATUS and STATUSTEXT
from the per-tick records, answers parameter reads with the controller gains, and forwards arm/disarm,
scenario selection and PARAM_SET to the loop only when signed with ``telemetry.key_file``
(``tdfh_rt.sidecar.signing``); anything else is dropped and counted. ``check_telemetry`` and
``consumer_spec`` are its daemon side. Messages, rates and the signing rules: docs/telemetry.md."""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import socket
import threading
import time
from pathlib import Path

from tdfh_rt import ipc
from tdfh_rt.configbase import parse_endpoint
from tdfh_rt.control.gains import gain_table
from tdfh_rt.fileio import write_atomic
from tdfh_rt.sidecar.process import SidecarError
from tdfh_rt.sidecar.signing import load_key, signing_timestamp

COMPONENT_ID = 1
#: MAV_CMD_USER_1 selects the scenario and the disturbance case
CMD_SELECT = 31010
CMD_ARM_DISARM = 400
NAMED_VALUES = (("U_theta", "u_theta"), ("U_psi", "u_psi"), ("phi", "phi"), ("e_theta", "e_theta"),
                ("e_psi", "e_psi"))


class TelemetryError(SidecarError):
    """Telemetry cannot start: a bad endpoint, a socket that cannot be bound, a bad key file."""


def check_telemetry(tcfg, endpoint: str | None = None) -> dict:
    """Validate what telemetry needs, in the daemon before the sidecar starts. Lifecycle side.

    Returns {"endpoint", "key": bytes | None, "warning": str}. Raises TelemetryError (bad endpoint,
    a key file that exists but cannot be used, an unwritable timestamp file).
    """
    ep = endpoint or tcfg.endpoint
    try:
        parse_endpoint(ep)
    except ValueError as e:
        raise TelemetryError(f"--mavlink: {e}") from None
    warning = ""
    key = None
    if not tcfg.key_file:
        warning = ("telemetry: no telemetry.key_file: the command channel is off (telemetry only; "
                   "every command is dropped)")
    else:
        key = load_key(tcfg.key_file)
        if key is None:
            warning = (f"telemetry: key file '{tcfg.key_file}' does not exist: the command channel is "
                       "off (telemetry only); make it with: tdfh-rt keygen FILE")
    if tcfg.timestamp_file:
        tp = Path(tcfg.timestamp_file)
        parent = tp.parent if str(tp.parent) else Path(".")
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise TelemetryError(f"telemetry.timestamp_file: folder '{parent}' is not writable")
    return {"endpoint": ep, "key": key, "warning": warning}


# ------------------------------------------------------------------------------------ the consumer

class _Sender:
    """The file-like object pymavlink writes to: one datagram per packet, to the current peer."""

    def __init__(self, sock: socket.socket, peer) -> None:
        self.sock = sock
        self.peer = peer
        self.errors = 0

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            self.errors += 1


def _codec_class(mavlink2):
    """pymavlink's codec with a stricter signature check.

    pymavlink's own ``check_signature`` records a stream's timestamp before it checks the signature,
    so one forged packet with a large timestamp makes every later genuine packet of that stream look
    replayed. Here the signature is checked first (in constant time), and only a genuine packet
    moves the stream's timestamp. The timestamp rules are MAVLink's: strictly increasing per (link,
    system, component) stream, and a new stream at most one minute behind our own clock.
    """

    class Codec(mavlink2.MAVLink):
        def check_signature(self, msgbuf, srcSystem, srcComponent):
            sig = self.signing
            h = hashlib.sha256()
            h.update(sig.secret_key)
            h.update(msgbuf[:-6])
            if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
                return False
            tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
            timestamp = tlow + (thigh << 32)
            stream = (msgbuf[-13], srcSystem, srcComponent)
            last = sig.stream_timestamps.get(stream)
            if last is not None:
                if timestamp <= last:
                    return False
            elif timestamp + 6000 * 1000 < sig.timestamp:
                return False
            sig.stream_timestamps[stream] = timestamp
            sig.timestamp = max(sig.timestamp, timestamp)
            return True

    return Codec


def command_result(m, err: str) -> int:
    """The COMMAND_ACK result of a command the sidecar's ``forward`` refused with ``err``: FAILED
    when the loop sent no ack (it never took it, or took it and did not answer: not a refusal),
    DENIED for a selection out of range or an arm after an MCU reset, else TEMPORARILY_REJECTED (the
    state forbids it). ``m`` is the pymavlink dialect."""
    if err in (ipc.NO_ANSWER, ipc.NO_ACK):
        return m.MAV_RESULT_FAILED
    if err in (ipc.REFUSAL_REASONS[ipc.REFUSED_BAD_SELECTION], ipc.REFUSAL_REASONS[ipc.REFUSED_MCU_RESET]):
        return m.MAV_RESULT_DENIED
    return m.MAV_RESULT_TEMPORARILY_REJECTED


class MavlinkTelemetry:
    """The MAVLink telemetry consumer (sidecar side: ``consume``, ``close`` and its receive thread)."""

    name = "mavlink"

    def __init__(self, *, endpoint: str, system_id: int = 1, key_hex: str | None = None,
                 timestamp_file: str = "", allow_param_write: bool = False,
                 unsigned_reads: bool = True, attitude_hz: float = 50.0, named_value_hz: float = 10.0,
                 sys_status_hz: float = 1.0, gains=(), scenarios=(), scenario_index: int = 0,
                 case: int = 1, period: float = 0.001, reasons=()) -> None:
        from pymavlink.dialects.v20 import common as mavlink2   # lazy: pymavlink, a heavy library
        self.m = mavlink2
        kind, host, port = parse_endpoint(endpoint)
        self.endpoint = endpoint
        self.sysid = int(system_id)
        self.period = float(period)
        self.reasons = tuple(reasons)
        self.allow_param_write = bool(allow_param_write)
        self.gains = [[str(n), float(v)] for n, v in gains]
        self.scenarios = [str(s) for s in scenarios]
        self.scenario_index = int(scenario_index)
        self.case = int(case)
        self.timestamp_file = timestamp_file
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if kind == "udpin":
                sock.bind((host, port))
                peer = None
            else:
                sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
                peer = (host, port)
        except OSError as e:
            sock.close()
            raise TelemetryError(f"--mavlink: cannot bind {endpoint}: {e.strerror or e}") from None
        sock.settimeout(0.1)
        self.sock = sock
        self.udpin = kind == "udpin"
        self.out = _Sender(sock, peer)
        self.mav = _codec_class(mavlink2)(self.out, srcSystem=self.sysid, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self.key = bytes.fromhex(key_hex) if key_hex else None
        reads = {mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
                 mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME,
                 mavlink2.MAVLINK_MSG_ID_TIMESYNC, mavlink2.MAVLINK_MSG_ID_PING,
                 mavlink2.MAVLINK_MSG_ID_RADIO_STATUS}
        self._reads = frozenset(reads) if unsigned_reads else frozenset()
        if self.key is not None:
            ts = signing_timestamp()
            saved = self._read_timestamp()
            sig = self.mav.signing     # what mavutil's setup_signing does, on the bare codec
            sig.secret_key = self.key
            sig.sign_outgoing = True
            sig.allow_unsigned_callback = self._allow_unsigned
            sig.link_id = 0
            sig.timestamp = max(ts, saved + 1)
        self._tx_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.link = None
        # rates (wall clock)
        self._att_every = 1.0 / attitude_hz
        self._named_every = 1.0 / named_value_hz if named_value_hz > 0 else math.inf
        self._sys_every = 1.0 / sys_status_hz
        now = time.monotonic()
        self._next_att = now
        self._next_named = now if named_value_hz > 0 else math.inf   # 0 Hz: never, not once
        self._next_sys = now
        self._next_hb = now
        self._next_ts_save = now + 60.0
        # latest state, from the records
        self._latest = None
        self._latest_at = 0.0
        self._state = None
        self._prev_att = None
        self._worst_compute_ns = 0
        self._text_id = 0
        I = ipc.FIELD_INDEX
        self._i = {k: I[k] for k in ("t_loop", "state", "mode", "flags", "theta", "psi", "u_theta",
                                     "u_psi", "phi", "e_theta", "e_psi", "compute_ns", "seq")}
        self.counts = {"sent": 0, "heartbeats": 0, "attitudes": 0, "named_values": 0, "sys_status": 0,
                       "statustexts": 0, "params_sent": 0, "received": 0, "rejected_unsigned": 0,
                       "rejected_bad_signature": 0, "dropped_no_key": 0, "malformed": 0,
                       "not_for_us": 0, "ignored": 0, "commands_accepted": 0, "commands_refused": 0,
                       "param_sets": 0}

    # ------------------------------------------------------------------ sidecar hooks
    def attach(self, link) -> None:
        """The sidecar is up: start the receive thread (it serves requests and the heartbeat)."""
        self.link = link
        self._thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._thread.start()

    def consume(self, records) -> None:
        i = self._i
        i_state, i_flags, i_cn = i["state"], i["flags"], i["compute_ns"]
        worst = self._worst_compute_ns
        for r in records:
            st = r[i_state]
            if st != self._state:
                self._state_changed(st, r[i_flags])
            c = r[i_cn]
            if c > worst:
                worst = c
        self._worst_compute_ns = worst
        last = records[-1]
        self._latest = last
        self._latest_at = time.monotonic()
        now = self._latest_at
        if now >= self._next_att:
            self._next_att = max(self._next_att + self._att_every, now - self._att_every)
            self._send_attitude(last)
        if now >= self._next_named:
            self._next_named = max(self._next_named + self._named_every, now - self._named_every)
            ms = self._ms(last)
            with self._tx_lock:
                for mav_name, field in NAMED_VALUES:
                    v = last[i[field]]
                    self.mav.named_value_float_send(ms, mav_name.encode(), v if math.isfinite(v) else math.nan)
                self.counts["named_values"] += len(NAMED_VALUES)
                self.counts["sent"] += len(NAMED_VALUES)

    def close(self) -> dict:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        if self.key is not None:
            self._save_timestamp()
        sig = self.mav.signing
        out = dict(self.counts)
        out.update(endpoint=self.endpoint, system_id=self.sysid, signed=self.key is not None,
                   send_errors=self.out.errors,
                   peer=f"{self.out.peer[0]}:{self.out.peer[1]}" if self.out.peer else None,
                   good_signatures=sig.goodsig_count, scenario=self._scenario_name(), case=self.case)
        try:
            self.sock.close()
        except OSError:
            pass
        return out

    # ------------------------------------------------------------------ sending
    def _send(self, fn, *args, count: str | None = None) -> None:
        with self._tx_lock:
            fn(*args)
            self.counts["sent"] += 1
            if count:
                self.counts[count] += 1

    def _ms(self, rec) -> int:
        return int(round(rec[self._i["t_loop"]] * 1000.0)) & 0xFFFFFFFF

    def _send_attitude(self, rec) -> None:
        i = self._i
        t = rec[i["t_loop"]]
        th = rec[i["theta"]]
        ps = rec[i["psi"]]
        dth = dps = 0.0
        prev = self._prev_att
        if prev is not None and t > prev[0]:
            dt = t - prev[0]
            dth = (th - prev[1]) / dt
            dps = (ps - prev[2]) / dt
        self._prev_att = (t, th, ps)
        yaw = math.atan2(math.sin(ps), math.cos(ps)) if abs(ps) > math.pi else ps
        vals = [th, yaw, dth, dps]
        vals = [v if math.isfinite(v) else math.nan for v in vals]
        self._send(self.mav.attitude_send, self._ms(rec), 0.0, vals[0], vals[1], 0.0, vals[2], vals[3],
                   count="attitudes")

    def _heartbeat(self) -> None:
        m = self.m
        st = self._state
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = 0
        if self._latest is not None:
            mode = self._latest[self._i["mode"]]
        if st is None:
            status = m.MAV_STATE_BOOT
        elif time.monotonic() - self._latest_at > 1.0:
            status = m.MAV_STATE_CRITICAL   # the loop has stopped handing over records
        elif st == ipc.STATE_FAILSAFE:
            status = m.MAV_STATE_CRITICAL
        elif st in (ipc.STATE_ARMING, ipc.STATE_ACTIVE):
            status = m.MAV_STATE_ACTIVE
        else:
            status = m.MAV_STATE_STANDBY
        if st in (ipc.STATE_ARMING, ipc.STATE_ACTIVE):
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        if st == ipc.STATE_ACTIVE:
            base |= (m.MAV_MODE_FLAG_AUTO_ENABLED if mode == ipc.MODE_SCENARIO else
                     m.MAV_MODE_FLAG_GUIDED_ENABLED if mode == ipc.MODE_SETPOINT else
                     m.MAV_MODE_FLAG_STABILIZE_ENABLED)
        custom = ((st or 0) & 0xF) | ((mode & 0xF) << 4) | (((self.scenario_index + 1) & 0xFF) << 8) \
            | ((self.case & 0xFF) << 16)
        self._send(self.mav.heartbeat_send, m.MAV_TYPE_HELICOPTER, m.MAV_AUTOPILOT_GENERIC, base, custom,
                   status, count="heartbeats")

    def _sys_status(self) -> None:
        m = self.m
        sensors = (m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | m.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
        st = self._state
        enabled = sensors if st == ipc.STATE_ACTIVE else 0
        health = 0 if st == ipc.STATE_FAILSAFE else sensors
        load = min(1000, int(self._worst_compute_ns / (self.period * 1e9) * 1000))
        self._worst_compute_ns = 0
        dropped = 0
        if self.link is not None:
            try:
                dropped = int(self.link.status().get("dropped") or 0)
            except Exception:
                dropped = 0
        c = self.counts
        rejected = c["rejected_unsigned"] + c["rejected_bad_signature"] + c["dropped_no_key"]
        self._send(self.mav.sys_status_send, sensors, enabled, health, load, 0xFFFF, -1, -1, 0,
                   min(rejected, 0xFFFF), min(dropped, 0xFFFF), min(c["malformed"], 0xFFFF), 0, 0,
                   count="sys_status")

    def statustext(self, severity: int, text: str) -> None:
        """One STATUSTEXT, in 50-character chunks (MAVLink 2 id / chunk_seq) when longer."""
        data = text.encode("ascii", "replace")
        if len(data) <= 50:
            self._send(self.mav.statustext_send, severity, data, 0, 0, count="statustexts")
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[k:k + 50] for k in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._send(self.mav.statustext_send, severity, chunk, self._text_id, seq, count="statustexts")

    def _state_changed(self, st: int, flags: int) -> None:
        m = self.m
        self._state = st
        name = ipc.STATE_NAMES[st] if st < len(ipc.STATE_NAMES) else f"state {st}"
        if st == ipc.STATE_FAILSAFE:
            code = flags >> 10
            why = self.reasons[code] if 0 < code < len(self.reasons) else "unknown reason"
            self.statustext(m.MAV_SEVERITY_CRITICAL, f"tdfh-rt: FAILSAFE: {why}")
        elif st == ipc.STATE_ARMING:
            self.statustext(m.MAV_SEVERITY_NOTICE, f"tdfh-rt: ARMING ({self._scenario_name()} case {self.case})")
        else:
            self.statustext(m.MAV_SEVERITY_INFO, f"tdfh-rt: {name}")

    # ------------------------------------------------------------------ receiving
    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        return msg_id in self._reads

    def _rx_loop(self) -> None:
        m = self.m
        mav = self.mav
        sig = mav.signing
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= self._next_hb:
                self._next_hb = max(self._next_hb + 1.0, now - 1.0)
                self._safe(self._heartbeat)
            if now >= self._next_sys:
                self._next_sys = max(self._next_sys + self._sys_every, now - self._sys_every)
                self._safe(self._sys_status)
            if self.key is not None and now >= self._next_ts_save:
                self._next_ts_save = now + 60.0
                with self._tx_lock:
                    sig.timestamp = max(sig.timestamp, signing_timestamp())
                self._save_timestamp()
            try:
                data, addr = self.sock.recvfrom(4096)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                if self._stop.is_set():
                    break
                time.sleep(0.05)
                continue
            self._safe(self._datagram, data, addr, m, mav, sig)

    def _safe(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:  # nothing a peer sends may stop the channel
            self.counts.setdefault("internal_errors", 0)
            self.counts["internal_errors"] += 1
            self.counts["last_internal_error"] = f"{type(e).__name__}: {e}"

    def _datagram(self, data: bytes, addr, m, mav, sig) -> None:
        # one datagram holds whole packets: start each one with an empty parser buffer
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = m.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        bad0, rej0 = sig.badsig_count, sig.reject_count
        msgs = mav.parse_buffer(data) or []
        leftover = mav.buf_len() > 0
        rejected = sig.reject_count - rej0
        badsig = min(sig.badsig_count - bad0, rejected)
        self.counts["rejected_bad_signature"] += badsig
        self.counts["rejected_unsigned"] += rejected - badsig
        if leftover:
            self.counts["malformed"] += 1
        for msg in msgs:
            if isinstance(msg, m.MAVLink_bad_data):
                if "signature" not in str(getattr(msg, "reason", "")).lower():
                    self.counts["malformed"] += 1
                continue
            self.counts["received"] += 1
            if self.udpin:
                self.out.peer = addr
            self._message(msg)

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts in (0, self.sysid) and tc in (0, COMPONENT_ID):
            return True
        self.counts["not_for_us"] += 1
        return False

    def _message(self, msg) -> None:
        m = self.m
        mid = msg.get_msgId()
        if mid in (m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_SYSTEM_TIME, m.MAVLINK_MSG_ID_TIMESYNC,
                   m.MAVLINK_MSG_ID_PING, m.MAVLINK_MSG_ID_RADIO_STATUS):
            return
        if mid == m.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_us(msg):
                for k in range(len(self.gains)):
                    self._param_value(k)
            return
        if mid == m.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._for_us(msg):
                k = self._param_index(msg.param_index, msg.param_id)
                if k is not None:
                    self._param_value(k)
            return
        # everything below acts: it must carry a good signature
        if self.key is None:
            self.counts["dropped_no_key"] += 1
            return
        if not getattr(msg, "_signed", False):  # an unsigned read let through by the callback
            self.counts["rejected_unsigned"] += 1
            return
        if mid == m.MAVLINK_MSG_ID_COMMAND_LONG:
            if self._for_us(msg):
                self._command_long(msg)
        elif mid == m.MAVLINK_MSG_ID_COMMAND_INT:
            if self._for_us(msg):
                self._ack(msg, m.MAV_RESULT_UNSUPPORTED)
                self.counts["commands_refused"] += 1
        elif mid == m.MAVLINK_MSG_ID_PARAM_SET:
            if self._for_us(msg):
                self._param_set(msg)
        else:
            self.counts["ignored"] += 1

    # ---- parameters
    def _param_index(self, index: int, name) -> int | None:
        if 0 <= index < len(self.gains):
            return index
        name = name.decode("ascii", "replace") if isinstance(name, bytes) else str(name)
        name = name.rstrip("\x00")
        for k, (n, _) in enumerate(self.gains):
            if n == name:
                return k
        return None

    def _param_value(self, k: int) -> None:
        n, v = self.gains[k]
        self._send(self.mav.param_value_send, n.encode(), v, self.m.MAV_PARAM_TYPE_REAL32, len(self.gains), k,
                   count="params_sent")

    def _param_set(self, msg) -> None:
        m = self.m
        self.counts["param_sets"] += 1
        k = self._param_index(-1, msg.param_id)
        if k is None:
            self.statustext(m.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown parameter '{msg.param_id}'")
            return
        name = self.gains[k][0]
        value = float(msg.param_value)
        if not self.allow_param_write:
            self.statustext(m.MAV_SEVERITY_WARNING,
                            f"PARAM_SET {name}: parameters are read-only (telemetry.allow_param_write)")
            self._param_value(k)
            return
        if self.link is None:
            return
        r = self.link.forward("set_gain", ipc.SET_GAIN, k, value, 0.0, detail=f"{name} = {value:.9g}",
                              source=f"mavlink {msg.get_srcSystem()}/{msg.get_srcComponent()}")
        if r.get("ok"):
            self.gains[k][1] = value
        else:
            self.statustext(m.MAV_SEVERITY_WARNING, f"PARAM_SET {name} refused: {r.get('error')}")
        self._param_value(k)

    # ---- commands
    def _ack(self, msg, result: int) -> None:
        self._send(self.mav.command_ack_send, msg.command, result, 0, 0, msg.get_srcSystem(),
                   msg.get_srcComponent())

    def _refuse(self, msg, result: int, text: str) -> None:
        self.counts["commands_refused"] += 1
        self.statustext(self.m.MAV_SEVERITY_WARNING, text)   # the reason first, then the answer
        self._ack(msg, result)

    def _scenario_name(self) -> str:
        if 0 <= self.scenario_index < len(self.scenarios):
            return self.scenarios[self.scenario_index]
        return "?"

    def _command_long(self, msg) -> None:
        m = self.m
        cmd = msg.command
        source = f"mavlink {msg.get_srcSystem()}/{msg.get_srcComponent()}"
        if cmd == CMD_ARM_DISARM:
            p1 = msg.param1
            if p1 == 1.0:
                what, code = "arm", ipc.ARM
            elif p1 == 0.0:
                what, code = "disarm", ipc.DISARM
            else:
                self._refuse(msg, m.MAV_RESULT_DENIED, f"arm/disarm: param1 {p1:g} (allowed: 1 arm, 0 disarm)")
                return
            self._forwarded(msg, what, code, 0, 0.0, "", source)
            return
        if cmd == CMD_SELECT:
            p1, p2 = msg.param1, msg.param2
            n = len(self.scenarios)
            if not n:
                self._refuse(msg, m.MAV_RESULT_DENIED, "select: this run takes no scenario selection")
                return
            if not (p1 == int(p1) and 0 <= p1 <= n) if math.isfinite(p1) else True:
                self._refuse(msg, m.MAV_RESULT_DENIED, f"select: scenario {p1:g} (allowed: 1-{n}, 0 = keep; "
                             + ", ".join(f"{k + 1} {s}" for k, s in enumerate(self.scenarios)) + ")")
                return
            if not (p2 == int(p2) and 0 <= p2 <= 5) if math.isfinite(p2) else True:
                self._refuse(msg, m.MAV_RESULT_DENIED, f"select: case {p2:g} (allowed: 1-5, 0 = keep)")
                return
            index = int(p1) - 1 if p1 else self.scenario_index
            case = int(p2) if p2 else self.case
            detail = f"scenario {self.scenarios[index]} case {case}"
            if self._forwarded(msg, "select", ipc.SELECT, index, float(case), detail, source):
                self.scenario_index, self.case = index, case
                self.link.note("select", detail)   # the MCAP log and the report read it
                self.statustext(m.MAV_SEVERITY_INFO, f"tdfh-rt: selected {detail}")
            return
        self._refuse(msg, m.MAV_RESULT_UNSUPPORTED, f"command {cmd}: not supported (arm/disarm 400, select 31010)")

    def _forwarded(self, msg, what: str, code: int, mode: int, a1: float, detail: str, source: str) -> bool:
        m = self.m
        if self.link is None:
            self._refuse(msg, m.MAV_RESULT_FAILED, f"{what}: the daemon is not ready")
            return False
        r = self.link.forward(what, code, mode, a1, 0.0, detail=detail, source=source)
        if r.get("ok"):
            self.counts["commands_accepted"] += 1
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            return True
        err = r.get("error") or "refused"
        self._refuse(msg, command_result(m, err), f"{what} refused: {err}")
        return False

    # ---- the signing timestamp
    def _read_timestamp(self) -> int:
        if not self.timestamp_file:
            return 0
        try:
            return int(Path(self.timestamp_file).read_text().strip() or 0)
        except (OSError, ValueError):
            return 0

    def _save_timestamp(self) -> None:
        if not self.timestamp_file:
            return
        try:
            write_atomic(self.timestamp_file, f"{self.mav.signing.timestamp}\n")
        except OSError:
            self.counts["timestamp_save_errors"] = self.counts.get("timestamp_save_errors", 0) + 1


# ------------------------------------------------------------------------------------ daemon side

def consumer_spec(cfg, telemetry: dict, *, controller, choices, case: int, reasons) -> tuple:
    """The sidecar consumer spec of the telemetry (``reasons``: the failsafe reason names, by
    number). Lifecycle side."""
    t = cfg.telemetry
    key = telemetry["key"]
    return ("tdfh_rt.sidecar.telemetry:MavlinkTelemetry",
            {"endpoint": telemetry["endpoint"], "system_id": t.system_id,
             "key_hex": key.hex() if key else None, "timestamp_file": t.timestamp_file,
             "allow_param_write": t.allow_param_write, "unsigned_reads": t.unsigned_reads,
             "attitude_hz": t.attitude_hz, "named_value_hz": t.named_value_hz,
             "sys_status_hz": t.sys_status_hz, "gains": [list(g) for g in gain_table(controller)],
             "scenarios": [s.name for s, _ in choices], "scenario_index": 0, "case": case,
             "period": cfg.loop.period, "reasons": list(reasons)})
