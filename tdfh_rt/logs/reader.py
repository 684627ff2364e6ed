"""Reading run logs back (lifecycle side): ``info`` (channels, counts, drops, a clean end, every
chunk's CRC), ``recover`` (a cut or damaged file rewritten into a valid one, naming the ticks lost),
``load`` (a ``RunLog``), ``verify`` (the logged controller re-run on the logged data, bit for bit) and
``what_if`` (other gains, open loop and re-simulated). A bad file raises ``LogError`` (exit 2 on the
command line). The commands are ``tdfh_rt.cli.logs``; docs/logging.md."""

from __future__ import annotations

import bisect
import contextlib
import gc
import json
import math
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import orjson      # 5x faster than json.loads on a JSON message, the same values (docs/logging.md)

from tdfh_rt.config import ConfigError, ScenarioConfig, config_only, deep_merge, read_toml, validate_config
from tdfh_rt.controllers import make_controller
from tdfh_rt.errors import SetupError
from tdfh_rt.control.gains import set_gain
from tdfh_rt.ipc.layout import FLAG_HELD, FLAG_OVERRUN
from tdfh_rt.ipc.mailbox import NO_ACK
from tdfh_rt.logs import scan as mcapscan
from tdfh_rt.logs import ticks as tickcodec
from tdfh_rt.logs.scan import MAGIC, footer_of
from tdfh_rt.logs.ticks import TICK_TOPIC, TickDecodeError
from tdfh_rt.sidecar.mcaplog import CONFIG_TOPIC, EVENT_TOPIC, SUMMARY_META
from tdfh_rt.sidecar.process import GAIN_EVENT


class LogError(SetupError):
    """A missing, truncated or foreign log file; the message says what to do."""


def _open(path: str | Path):
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.is_dir():
        raise LogError(f"{p}: is a folder, not an MCAP file")
    try:
        with open(p, "rb") as f:
            head = f.read(9)
    except OSError as e:
        raise LogError(f"{p}: cannot be read: {e.strerror or e}") from None
    magic = head[:8]
    if magic != MAGIC:
        if len(magic) < 8 and MAGIC.startswith(magic):
            raise LogError(f"{p}: cut to {len(magic)} byte(s), shorter than the MCAP magic; "
                           "nothing in it can be recovered")
        if len(head) == 9 and head[8] == 1 and sum(a != b for a, b in zip(magic, MAGIC)) <= 2:
            # a Header record follows: an MCAP file whose first bytes are damaged
            raise LogError(f"{p}: damaged MCAP magic; {recover_hint(p)}")
        raise LogError(f"{p}: not an MCAP file (bad magic)")
    return p


def recover_hint(p: Path) -> str:
    return f"rewrite it with: tdfh-rt log recover {p} FIXED.mcap"


def _summary_or_hint(p: Path):
    from mcap.reader import make_reader   # lazy: the mcap library is kept off load and verify
    with open(p, "rb") as f:
        if footer_of(f) is None:
            raise LogError(f"{p}: unfinished or cut MCAP (no footer at its end); {recover_hint(p)}")
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        # the library's parser raises many types on damaged bytes (OSError on a seek before the
        # start of a tiny file, UnicodeDecodeError, its own McapError, struct.error...): all of them
        # mean the file is cut or damaged here, not a fault of this program
        except Exception as e:
            raise LogError(f"{p}: unfinished, truncated or damaged MCAP ({type(e).__name__}); "
                           f"{recover_hint(p)}") from None
    if summary is None:
        raise LogError(f"{p}: no summary section (unfinished file); {recover_hint(p)}")
    return summary


def _metadata(reader) -> dict[str, dict]:
    return {m.name: dict(m.metadata) for m in reader.iter_metadata()}


NO_CLEAN_END = "no clean end: the log stops without its end-of-run summary (the daemon or its sidecar " \
               "was killed)"


def clean_end(meta: dict) -> bool:
    """Whether the run's log was finished by the daemon (metadata of ``load`` or ``info``)."""
    return SUMMARY_META in meta


def info(path, *, check: bool = False) -> dict:
    """Channels, counts, time range and the writer's drop counters; with ``check``, every record of
    the file is read and every chunk's CRC checked (``out["check"]``)."""
    p = _open(path)
    summary = _summary_or_hint(p)
    st = summary.statistics
    channels = {}
    for cid, ch in summary.channels.items():
        sch = summary.schemas.get(ch.schema_id)
        channels[ch.topic] = {"messages": st.channel_message_counts.get(cid, 0) if st else None,
                              "encoding": ch.message_encoding, "schema": sch.name if sch else None}
    from mcap.reader import make_reader   # lazy: the mcap library is kept off load and verify
    with open(p, "rb") as f:
        try:
            meta = _metadata(make_reader(f))
        except Exception:  # damaged metadata records: the rest of the answer stands (see --check)
            meta = {}
    run = meta.get("tdfh-rt", {})
    end = meta.get(SUMMARY_META, {})
    try:
        drops = {k: int(end.get(k, 0)) for k in ("gaps", "missing", "skipped", "skipped_ticks",
                                                  "nulls")} if end else None
    except ValueError:
        drops = None
    out = {"file": str(p), "bytes": p.stat().st_size, "channels": channels,
           "messages": st.message_count if st else None,
           "start_ns": st.message_start_time if st else None,
           "end_ns": st.message_end_time if st else None,
           "duration_s": ((st.message_end_time - st.message_start_time) / 1e9) if st else None,
           "run": run, "clean_end": clean_end(meta), "drops": drops}
    if "tdfh-rt-recovered" in meta:
        out["recovered"] = meta["tdfh-rt-recovered"]
    if TICK_TOPIC not in channels:
        raise LogError(f"{p}: an MCAP file, but not a tdfh-rt run log (no {TICK_TOPIC} channel)")
    if check:
        out["check"] = check_file(p)
    return out


def check_file(path) -> dict:
    """Read every record of a file, decompress every chunk and check its CRC, the data section's
    CRC and the summary's; ``ok`` is True when nothing is damaged."""
    p = Path(path)
    s = mcapscan.read(p, messages=False)
    damage = [{"offset": d.offset, "bytes": d.length, "what": d.what, "chunk": d.chunk}
              for d in s.damage]
    problems = [f"byte {d['offset']}: {d['what']}" for d in damage]
    if not s.magic_ok:
        problems.insert(0, "byte 0: bad magic")
    if not s.finished:
        problems.append("no valid footer and closing magic (unfinished or cut)")
    if s.data_crc == "bad":
        problems.append("the data section's CRC does not match (damage outside the chunks: "
                        "the header, metadata or message indexes)")
    if s.summary_crc == "bad":
        problems.append("the summary section's CRC does not match (counts and indexes are damaged)")
    return {"ok": s.intact, "chunks": s.chunks, "chunks_ok": s.chunks_ok,
            "data_crc": s.data_crc, "summary_crc": s.summary_crc, "unchecked_chunks": s.unchecked,
            "damage": damage, "problems": problems}


def _t(ns, t0) -> str:
    return "?" if ns is None or t0 is None else f"{(ns - t0) / 1e9:.3f}"


class _Copy:
    """The ``mcapscan.scan`` sink of ``recover``: writes the messages of each intact chunk as they
    are read, and notes the last tick before and the first tick after each damaged stretch."""

    def __init__(self, writer) -> None:
        self.w = writer
        self.schema_map: dict[int, int] = {}
        self.chan_map: dict[int, int] = {}
        self.saved = self.ticks = self.unknown = self.undecodable = 0
        self.config = None            # (log_time, data) of the first config message
        self.last_tick = None         # (seq, log_time)
        self.last_tick_data = None    # the last tick's (message encoding, payload), for the end
                                      # marker of an unclean run
        self.event_channel = None     # the output channel of the events, once one was copied
        self.last_saved_tick = None
        self.losses: list[dict] = []
        self._open: list[dict] = []   # losses still waiting for the tick after them
        self._seen = 0                # damage records of the scan taken into account
        self._since = 0               # messages since the last damaged chunk

    def _channel(self, s, cid: int):
        ch = s.channels.get(cid) or s.summary_channels.get(cid)
        if ch is None:
            return None
        if cid not in self.chan_map:
            topic, enc, sid, meta = ch
            sch = s.schemas.get(sid) or s.summary_schemas.get(sid)
            if sid and sid not in self.schema_map and sch is not None:
                self.schema_map[sid] = self.w.register_schema(*sch)
            self.chan_map[cid] = self.w.register_channel(topic, enc, self.schema_map.get(sid, 0),
                                                         dict(meta))
        return ch

    def damage(self, s) -> None:
        for d in s.damage[self._seen:]:
            if not d.chunk:            # a record between chunks: no message is in it
                continue
            if self.losses and self._since == 0:     # no message between: one stretch
                o = self.losses[-1]
                o["bytes"] += d.length
                o["what"] += f"; byte {d.offset}: {d.what}"
                o["end_ns"] = d.end_ns if d.end_ns is not None else o["end_ns"]
                continue
            o = {"offset": d.offset, "bytes": d.length, "what": f"byte {d.offset}: {d.what}",
                 "after_seq": self.last_tick[0] if self.last_tick else None,
                 "after_ns": self.last_tick[1] if self.last_tick else None,
                 "before_seq": None, "before_ns": None, "end_ns": d.end_ns}
            self.losses.append(o)
            self._open.append(o)
            self._since = 0
        self._seen = len(s.damage)

    def __call__(self, s, msgs) -> None:
        self.damage(s)
        check = s.unchecked > 0      # a chunk without CRC: make sure its JSON decodes
        for cid, seq, lt, pt, data in msgs:
            ch = self._channel(s, cid)
            if ch is None:
                self.unknown += 1
                continue
            if ch[0] == TICK_TOPIC and ch[1] != tickcodec.JSON:
                # a binary tick is decoded in every chunk (a few us, its lengths and name): the
                # readers refuse one that does not decode, so the recovered file leaves it out
                try:
                    tickcodec.decode_one(ch[1], data)
                except ValueError:   # TickDecodeError
                    self.undecodable += 1
                    continue
            elif check and ch[1] == "json":
                try:
                    json.loads(data)
                except ValueError:   # UnicodeDecodeError and JSONDecodeError are ValueErrors
                    self.undecodable += 1
                    continue
            self.w.add_message(self.chan_map[cid], log_time=lt, publish_time=pt, sequence=seq, data=data)
            self.saved += 1
            self._since += 1
            if ch[0] == TICK_TOPIC:
                self.ticks += 1
                self.last_tick = (seq, lt)
                self.last_tick_data = (ch[1], data)
                for o in self._open:
                    o["before_seq"], o["before_ns"] = seq, lt
                self._open = []
            elif ch[0] == CONFIG_TOPIC and self.config is None:
                self.config = (lt, data)
            elif ch[0] == EVENT_TOPIC:
                self.event_channel = self.chan_map[cid]

    def end_marker(self) -> None:
        """A last ``end`` event at the last tick that survived: the run did not end cleanly."""
        if self.last_tick is None or self.event_channel is None:
            return
        seq, lt = self.last_tick
        try:
            d = tickcodec.decode_one(*self.last_tick_data)
            where = f" at tick {d['seq']} (t_loop {d['t_loop']:.3f} s, {d.get('state_name')})"
            ev = {"t": d["t_loop"], "seq": d["seq"], "kind": "end", "detail": NO_CLEAN_END + where}
        except (ValueError, KeyError, TypeError):
            ev = {"t": None, "seq": None, "kind": "end", "detail": NO_CLEAN_END}
        self.w.add_message(self.event_channel, log_time=lt, publish_time=lt, sequence=0xFFFFFFFF,
                           data=json.dumps(ev).encode())

    def finish(self, s) -> list[dict]:
        """The losses, with their tick counts and run times."""
        self.damage(s)
        t0 = self.config[0] if self.config else None
        rate = None
        try:
            rate = float(json.loads(self.config[1])["config"]["loop"]["rate_hz"])
        except (ValueError, KeyError, TypeError):
            pass
        for o in self.losses:
            a, b = o["after_seq"], o["before_seq"]
            o["lost_ticks"] = (b - a - 1) if a is not None and b is not None else None
            if a is None and b is not None:
                o["lost_ticks"] = b          # the ticks from seq 0 on
            if (b is None and a is not None and o["end_ns"] is not None and rate
                    and o["end_ns"] >= o["after_ns"]):
                # the end of the run: the chunk's header gives the time of its last message
                o["lost_ticks"] = round((o["end_ns"] - o["after_ns"]) / 1e9 * rate)
            o["t_from"] = _t(o["after_ns"], t0)
            o["t_to"] = _t(o["before_ns"] if o["before_ns"] is not None else o["end_ns"], t0)
        return self.losses


def _describe_loss(o: dict) -> str:
    if o["before_seq"] is not None:
        n = o["lost_ticks"]
        if n == 0:
            return f"no tick lost ({o['what']})"
        first = 0 if o["after_seq"] is None else o["after_seq"] + 1
        return (f"{n} tick(s) lost, seq {first}-{o['before_seq'] - 1}, between t = {o['t_from']} s and "
                f"t = {o['t_to']} s; {o['what']}")
    if o["after_seq"] is None:
        return f"every tick lost; {o['what']}"
    tail = f"the ticks after seq {o['after_seq']} (t = {o['t_from']} s) are lost"
    if o["lost_ticks"] is not None:
        tail += f", about {o['lost_ticks']} by the time span of the chunk (to t = {o['t_to']} s)"
    return f"{tail}; {o['what']}"


def recover(src, dst) -> dict:
    """Copy every message of the intact chunks of ``src`` into a new, finished file ``dst``; a
    damaged chunk is skipped, and the result says how many ticks were lost and where. Nothing is
    written when no tick and no config survive (LogError)."""
    from mcap.writer import CompressionType, Writer   # lazy: kept off load and verify
    p = _open_for_recovery(src)
    out = Path(dst)
    if out.resolve() == p.resolve():
        raise LogError("log recover: OUT must differ from IN (nothing already written is overwritten)")
    if out.exists():
        raise LogError(f"log recover: {out} exists; choose a new file name")
    tmp = out.with_name(out.name + ".partial")
    try:
        with open(tmp, "wb") as fout:
            w = Writer(fout, chunk_size=1 << 20, compression=CompressionType.ZSTD,
                       **mcapscan.writer_crcs(Writer))
            w.start(profile="", library="tdfh-rt recover")
            copy = _Copy(w)
            s = mcapscan.read(p, sink=copy)
            losses = copy.finish(s)
            if not copy.ticks or copy.config is None:
                missing = " and ".join(x for x, n in (("no complete tick", copy.ticks),
                                                      ("no config", copy.config)) if not n)
                raise LogError(f"log recover: {p} holds {missing} that can be read ({copy.saved} "
                               f"message(s) intact); nothing to recover, no file written")
            lost = [_describe_loss(o) for o in losses]
            clean = any(name == SUMMARY_META for name, _ in s.metadata)
            if not clean:
                copy.end_marker()
            for name, data in s.metadata:
                if name != "tdfh-rt-recovered":
                    w.add_metadata(name, data)
            w.add_metadata("tdfh-rt-recovered", {
                "from": p.name, "messages": str(copy.saved), "ticks": str(copy.ticks),
                "damaged": str(len(losses)),
                "lost_ticks": str(sum(o["lost_ticks"] or 0 for o in losses)),
                "losses": json.dumps(lost), "clean_end": str(clean).lower()})
            w.finish()
            fout.flush()
            os.fsync(fout.fileno())
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    last = s.damage[-1] if s.damage else None
    cut_chunk = last is not None and last.chunk and last.offset + last.length >= s.size
    notes = [f"byte {d.offset}: {d.what} (a record between chunks: no message in it)"
             for d in s.damage if not d.chunk and d.offset + d.length < s.size]
    if not s.data_end and not cut_chunk:
        seq, lt = copy.last_tick
        notes.append(f"the file ends at byte {s.size}, between chunks (cut or unfinished): the ticks "
                     f"after seq {seq} (t = {_t(lt, copy.config[0])} s), if the run wrote more, are lost")
    elif s.data_end and not s.finished:
        notes.append("the summary at the end of the file is cut or missing: every message was saved")
    return {"in": str(p), "out": str(out), "saved": copy.saved, "ticks": copy.ticks, "notes": notes,
            "chunks": s.chunks, "chunks_damaged": s.chunks - s.chunks_ok,
            "dropped_unknown_channel": copy.unknown, "dropped_undecodable": copy.undecodable,
            "losses": losses, "lost": lost, "clean_end": clean,
            "finished": s.finished, "stopped_at": "end of file" if s.intact else
            (losses[-1]["what"] if losses else "damage outside the chunks")}


def _open_for_recovery(src) -> Path:
    """``_open``, but a file whose magic alone is damaged is still worth a recovery."""
    try:
        return _open(src)
    except LogError as e:
        if "damaged MCAP magic" not in str(e):
            raise
        return Path(src)


# ------------------------------------------------------------------------------------------ reading

@dataclass
class RunLog:
    path: Path
    config: dict
    ticks: list[dict]
    events: list[dict]
    meta: dict


def load(path) -> RunLog:
    """Read a whole run log (ticks in sequence order). Every chunk is decompressed and its CRC
    checked (``tdfh_rt.logs.scan``): an unfinished, cut or damaged file raises LogError with the
    ``log recover`` hint instead of yielding wrong data."""
    return _decode(*_scan(path))


def _scan(path):
    """(path, the file's scan, channel id -> topic) of a whole, undamaged log, or LogError."""
    p = _open(path)
    s = mcapscan.read(p)
    if s.damage:
        d = s.damage[0]
        more = f" and {len(s.damage) - 1} more damaged record(s)" if len(s.damage) > 1 else ""
        cut = "cut" if not s.finished else "damaged"
        raise LogError(f"{p}: {cut} at byte {d.offset} ({d.what}){more}; {recover_hint(p)}")
    if not s.finished:
        raise LogError(f"{p}: no summary section (unfinished file); {recover_hint(p)}")
    channels = dict(s.summary_channels)
    channels.update(s.channels)
    return p, s, {cid: ch[0] for cid, ch in channels.items()}


def _tick_encodings(s, topics) -> dict[int, str]:
    """Channel id -> message encoding of the file's ``/tdfh/tick`` channels (one, in a run log:
    ``ros1``, or ``json`` in the logs written before the binary ticks)."""
    channels = dict(s.summary_channels)
    channels.update(s.channels)
    return {cid: ch[1] for cid, ch in channels.items() if topics.get(cid) == TICK_TOPIC}


def _one_encoding(encodings: dict[int, str]) -> str | None:
    """The tick channels' message encoding when they share one (always, in a run log), else None."""
    found = set(encodings.values())
    return found.pop() if len(found) == 1 else None


def _decode(p, s, topics, ticks=None) -> RunLog:
    """The ``RunLog`` of a scan; ``ticks=()`` skips decoding the ticks (the config and metadata
    only, for ``_verify_halves``). The ticks are decoded by ``tdfh_rt.logs.ticks.decode``, JSON or
    ROS 1 by their channel's message encoding, to the same dicts."""
    out: list[dict] = []
    events: list[dict] = []
    config = None
    loads = orjson.loads
    encodings = _tick_encodings(s, topics)
    one = _one_encoding(encodings)
    raw: list = []
    cids: list[int] = []              # the channel of each tick, only when the channels differ
    try:
        with _collector_off():
            for cid, _, _, _, data in s.messages:
                topic = topics.get(cid)
                if topic == TICK_TOPIC:
                    if ticks is None:
                        raw.append(data)
                        if one is None:
                            cids.append(cid)
                elif topic == EVENT_TOPIC:
                    events.append(loads(data))
                elif topic == CONFIG_TOPIC and config is None:
                    config = loads(data)
            if one is not None:
                out = tickcodec.decode(one, raw)
            else:
                out = [tickcodec.decode(encodings[c], (d,), k)[0]
                       for k, (c, d) in enumerate(zip(cids, raw))]
        if config is None or not (out or ticks is not None):
            raise LogError(f"{p}: not a tdfh-rt run log (no {CONFIG_TOPIC} or no {TICK_TOPIC} messages)")
        seqs = [d["seq"] for d in out]
        if seqs != sorted(seqs):       # the writer's order is the sequence's: sort only if not
            out.sort(key=lambda d: d["seq"])
    except TickDecodeError as e:      # a binary tick that is cut or garbled: what is wrong, and where
        raise LogError(f"{p}: a message does not decode ({e}); {recover_hint(p)}") from None
    except (ValueError, KeyError, TypeError) as e:    # JSON that does not decode, a tick without seq
        raise LogError(f"{p}: a message does not decode ({type(e).__name__}); {recover_hint(p)}") from None
    return RunLog(p, config, out, events, dict(s.metadata))


@contextlib.contextmanager
def _collector_off():
    """The cyclic garbage collector paused while ticks are decoded: they hold no cycles, and the
    collector would walk the growing list of dicts again and again (about 0.1 s of a 150 s log)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _config_of(log: RunLog):
    try:
        cfg = validate_config(log.config["config"], source=f"{log.path} {CONFIG_TOPIC}")
        scen = ScenarioConfig.model_validate(log.config["scenario"])
    except ConfigError:
        raise
    except Exception as e:
        raise LogError(f"{log.path}: the logged config does not validate: {e}") from None
    return cfg, scen


_COMPARED = ("u_theta", "u_psi", "u_theta_raw", "u_psi_raw")


def _run_open_loop(ticks, controller, prev_state=None):
    """Feed the logged measurements through ``controller`` tick by tick; yields (tick, outputs).
    ``prev_state`` is the state before the first tick (None: none; 2 goes on without a reset)."""
    step = controller.step
    for d in ticks:
        active = d["state"] == 2
        if active and prev_state != 2:
            controller.reset()
        prev_state = d["state"]
        if not active:
            continue
        if (d.get("flags") or 0) & FLAG_HELD:
            # no new MCU sample on that tick: the controller did not step, the command was held
            yield d, (controller.u_theta, controller.u_psi, controller.u_theta_raw, controller.u_psi_raw)
            continue
        if d["theta"] is None or d["psi"] is None:
            yield d, None
            continue
        step(d["theta"], d["psi"], d["theta_ref"], d["theta_ref_d"], d["theta_ref_dd"], d["psi_ref"],
             d["psi_ref_d"], d["psi_ref_dd"], d["phi"])
        yield d, (controller.u_theta, controller.u_psi, controller.u_theta_raw, controller.u_psi_raw)


def _first_difference(ticks, controller, prev_state=None):
    """(ACTIVE ticks checked, the first one whose commands differ from the logged ones, or None).

    The same check as ``_run_open_loop`` followed by a comparison of each tick's outputs, in one
    loop on local names: ``replay --verify`` runs it on every tick of a log (docs/logging.md)."""
    n = 0
    step = controller.step
    for d in ticks:
        state = d["state"]
        if state != 2:
            prev_state = state
            continue
        if prev_state != 2:
            controller.reset()
        prev_state = 2
        n += 1
        if not (d.get("flags") or 0) & FLAG_HELD:
            theta = d["theta"]
            psi = d["psi"]
            if theta is None or psi is None:
                return n, _difference(d, None)
            step(theta, psi, d["theta_ref"], d["theta_ref_d"], d["theta_ref_dd"], d["psi_ref"],
                 d["psi_ref_d"], d["psi_ref_dd"], d["phi"])
        # held (no new MCU sample): the controller did not step, the command was held
        u1, u2 = controller.u_theta, controller.u_psi
        r1, r2 = controller.u_theta_raw, controller.u_psi_raw
        if u1 == d["u_theta"] and u2 == d["u_psi"] and r1 == d["u_theta_raw"] and r2 == d["u_psi_raw"]:
            continue
        out = (u1, u2, r1, r2)
        if any(not (a == b or (a != a and b is None)) for a, b in zip(out, (d[k] for k in _COMPARED))):
            return n, _difference(d, out)
    return n, None


def _difference(d, out):
    """The first difference of ``_first_difference``: the tick and its differing fields."""
    logged = tuple(d[k] for k in _COMPARED)
    diffs = {k: {"logged": lv, "replayed": rv} for k, lv, rv in
             zip(_COMPARED, logged, out or (None,) * 4) if lv != rv}
    return {"seq": d["seq"], "t": d["t"], "fields": diffs}


def _stepped(d) -> bool:
    """The controller stepped on this logged tick (ACTIVE, a new sample, both angles)."""
    return (d["state"] == 2 and not (d.get("flags") or 0) & FLAG_HELD
            and d["theta"] is not None and d["psi"] is not None)


def _resume(seg, make):
    """Take up the check after a gap in the middle of an ACTIVE stretch.

    The logged tick holds the controller's states after its step (``export_states``), so the
    controller is resumed from one tick and checked from the next. With an output average of N
    ticks the ring needs the last N raw commands and the phase of its wrap, which the log does not
    hold: each of the N candidate ticks is tried as the wrap, and the one that reproduces the
    following 2N ticks bit for bit is taken (the window doubles while several do). Returns (index in ``seg`` of the first checked tick,
    resumed controller) or None when no candidate reproduces. An ACTIVE stretch of fewer than 2N
    steps after the gap is left unchecked (the next arm resets the controller anyway).
    """
    n = make().output_average
    idx = []                       # indices in seg of the stepped ticks of the leading ACTIVE stretch
    end = len(seg)
    for i, d in enumerate(seg):
        if d["state"] != 2:
            end = i
            break
        if _stepped(d):
            idx.append(i)
    if len(idx) < 2 * n:           # too short a stretch to find the wrap: it goes unchecked
        return end, make()
    def resumed(c):
        ctrl = make()
        ctrl.resume(seg[idx[c]], [(seg[j]["u_theta_raw"], seg[j]["u_psi_raw"]) for j in idx[c - n + 1:c + 1]])
        return ctrl

    # Candidates that reproduce the window; while saturated (clamped, equal) commands leave more than
    # one, the window doubles, up to the end of the stretch.
    cands = list(range(n - 1, min(len(idx), 2 * n - 1)))
    span = 2 * n
    while True:
        cands = [c for c in cands
                 if _first_difference(seg[idx[c] + 1:idx[c] + 1 + span], resumed(c), prev_state=2)[1] is None]
        if len(cands) <= 1 or idx[cands[0]] + 1 + span >= end:
            break
        span *= 2
    return (idx[cands[0]] + 1, resumed(cands[0])) if cands else None


def verify(path, jobs: int | None = None) -> dict:
    """Bit-for-bit check of every logged ACTIVE command against a re-run of the logged controller.

    A lost record (a gap in the tick sequence: a full ring, or a chunk that ``log recover`` could not
    save) ends the controller's known history; the check takes up again from the states logged after
    the gap (``_resume``), and the result says how many ticks were lost and how many could not be
    checked for it.

    With ``jobs`` 2 (the default where the machine has two cores and this process one thread) a long
    log is checked in two processes, one half each (``_verify_halves``); the answer is the same as
    the one-process check, which runs whenever the halves cannot prove it (docs/logging.md).
    """
    if jobs is None:
        jobs = 2 if (os.cpu_count() or 1) >= 2 else 1
    if jobs >= 2 and hasattr(os, "fork") and threading.active_count() == 1:
        p, s, topics = _scan(path)
        out = _verify_halves(p, s, topics)
        if out is not None:
            return out
        log = _decode(p, s, topics)
        del s
    else:
        log = load(path)
    cfg, _ = _config_of(log)
    name = log.config["controller"]
    changes = _gain_changes(log.events)
    if isinstance(changes, str):
        return {"ok": False, "ticks": 0, "first_difference": None, "gaps": [],
                "error": f"the run's gain changes cannot be repeated: {changes}"}
    out, _ = _check(log.ticks, lambda: make_controller(name, cfg), _lost_note(log.meta),
                    changes=changes)
    if changes:
        out["gain_changes"] = len(changes)
    untold = _untold_gain_changes(log.events, len(changes))
    if not out["ok"] and untold:
        out["note"] = (f"the run changed {untold} gain(s) (set_gain, a MAVLink PARAM_SET) without "
                       "their values in this log (written before tdfh-rt logged them, or a change "
                       "the loop answered too late), so the check ran without those changes")
    if out["ok"]:
        out.update(controller=name, clean_end=clean_end(log.meta))
    return out


def _lost_note(meta) -> str:
    return " (ticks log recover could not save)" if "tdfh-rt-recovered" in meta else ""


def _check(t, make, lost: str, first=None, changes=()):
    """The check of the ticks ``t`` (in sequence order): (result, controller after the last tick).

    ``first`` is how the first stretch begins: None at the start of a log (a new controller), or
    (index of the first tick to check, the controller, the state before it) for a check that takes
    up in the middle of a log (``_verify_halves``). ``changes`` are the run's gain changes
    (``_gain_changes``): each is made, as the loop made it, after its (DISARMED) tick."""
    # A jump into a record flagged FLAG_OVERRUN is the loop skipping slots after a late wake: it
    # did not tick, so the controller did not step and the replay goes on. Any other jump is a lost
    # record.
    seqs = [d["seq"] for d in t]
    cuts = [i for i, (a, b) in enumerate(zip(seqs, seqs[1:]), 1)
            if b != a + 1 and not (b > a and (t[i].get("flags") or 0) & FLAG_OVERRUN)]
    # the stretches begin after each lost record and after each gain change's tick
    starts = sorted({0, *cuts, *(bisect.bisect_right(seqs, c[0]) for c in changes)} - {len(t)})
    gap_after = set(cuts)
    ctrl = first[1] if first else make()
    made = 0                  # changes made on ``ctrl``
    checked = 0
    gaps = []
    try:
        for k, (i, j) in enumerate(zip(starts, starts[1:] + [len(t)])):
            seg = t[i:j]
            start, prev_state = (first[0], first[2]) if (first and not k) else (0, None)
            if i in gap_after:
                before = t[i - 1]
                gap = {"after_seq": before["seq"], "missing": seg[0]["seq"] - before["seq"] - 1,
                       "unchecked": 0}
                gaps.append(gap)
                if seg[0]["state"] == 2:      # ACTIVE across the gap: resume from the logged states
                    got = _resume(seg, lambda: _made(make(), changes, seg[0]["seq"]))
                    if got is None:
                        return {"ok": False, "ticks": checked, "first_difference": None, "gaps": gaps,
                                "error": f"after the gap after tick {gap['after_seq']} "
                                         f"({gap['missing']} missing{lost}) the controller could not "
                                         f"be taken up from the logged states; the {checked} ACTIVE "
                                         "ticks before it reproduced bit for bit"}, ctrl
                    start, ctrl = got
                    prev_state = 2
                    gap["unchecked"] = sum(1 for d in seg[:start] if d["state"] == 2)
                    made = sum(1 for c in changes if c[0] < seg[0]["seq"])
            # the changes before this stretch (also those whose tick a gap lost)
            while made < len(changes) and changes[made][0] < seg[0]["seq"]:
                _repeat(ctrl, changes[made])
                made += 1
            n, diff = _first_difference(seg[start:], ctrl, prev_state)
            if diff is not None:
                return {"ok": False, "ticks": checked + n, "first_difference": diff, "gaps": gaps}, ctrl
            checked += n
    except _NotRepeated as e:
        return {"ok": False, "ticks": checked, "first_difference": None, "gaps": gaps,
                "error": str(e)}, ctrl
    return {"ok": True, "ticks": checked, "first_difference": None, "gaps": gaps}, ctrl


class _NotRepeated(Exception):
    """A logged gain change that the replayed controller refuses."""


def _repeat(ctrl, change) -> None:
    """Make the logged gain change ``(tick, index, value)`` on the replayed controller, as the loop
    made it; raises ``_NotRepeated`` when the controller refuses it."""
    at, index, value = change
    why = set_gain(ctrl, index, value)
    if why:
        raise _NotRepeated(f"the gain change on tick {at} (gain {index} = {value!r}) is refused on "
                           f"replay ({why}): the logged config's controller is not the one that ran")


def _made(ctrl, changes, seq):
    """``ctrl`` with the gain changes made before tick ``seq``."""
    for change in changes:
        if change[0] < seq:
            _repeat(ctrl, change)
    return ctrl


def _gain_changes(events):
    """The run's gain changes (a MAVLink PARAM_SET while DISARMED) as (tick, gain index, value),
    in tick order: the log's ``gain`` events, which hold the tick each took effect on and the exact
    value. A str says why they cannot be read."""
    out = []
    for e in events:
        if isinstance(e, dict) and e.get("kind") == GAIN_EVENT:
            try:
                x = json.loads(e["detail"])
                out.append((int(x["tick"]), int(x["index"]), float(x["value"])))
            except (KeyError, TypeError, ValueError):
                return f"a gain event that does not decode ({str(e.get('detail'))[:80]!r})"
    return sorted(out, key=lambda c: c[0])


def _untold_gain_changes(events, told: int) -> int:
    """Gain changes the log names without a ``gain`` event (``told`` of them have one):
    ``set_gain`` commands accepted (a log written before tdfh-rt logged their values), or taken by
    the loop but not answered (``NO_ACK``: the loop may have made the change). One not answered in
    time (``NO_ANSWER``) was never taken: the loop did not make it."""
    said = 0
    for e in events:
        detail = str(e.get("detail")) if isinstance(e, dict) and e.get("kind") == "command" else ""
        if ": set_gain " in detail and (detail.endswith(": accepted") or detail.endswith(f": {NO_ACK}")):
            said += 1
    return max(0, said - told)


#: ``replay --verify`` splits a log in two processes from this many ticks on (below, a fork and a
#: second decode cost more than they save)
HALVES_MIN_TICKS = 20_000


def _verify_halves(p, s, topics) -> dict | None:
    """``verify`` in two processes: this one checks the first half of the ticks, a forked child the
    second; None when the split cannot prove the one-process answer (then ``verify`` runs that).

    The child takes up at the middle tick as the check does after a gap (``_resume``: the logged
    controller states, and the output average's phase found by reproducing the next ticks). This
    process checks on past the middle into the child's first ticks (the overlap), so every
    tick is checked, and the child's resumed controller must equal, bit for bit in every number it
    holds, this process's controller after the same tick: then the two halves are the one-process
    check. A difference, an error, a lost record near the middle or ticks out of order are left to
    the one-process check, which gives its own answer (lifecycle side)."""
    encoding = _one_encoding(_tick_encodings(s, topics))
    if encoding is None:          # tick channels of two encodings: never written by a run
        return None
    raw = [data for cid, _, _, _, data in s.messages if topics.get(cid) == TICK_TOPIC]
    n = len(raw)
    if n < HALVES_MIN_TICKS:
        return None
    log = _decode(p, s, topics, ticks=())            # the config, the events and the metadata
    if any(isinstance(e, dict) and e.get("kind") == GAIN_EVENT for e in log.events):
        return None          # gains changed during the run: the one-process check repeats them
    cfg, _ = _config_of(log)
    name = log.config["controller"]
    make = lambda: make_controller(name, cfg)          # noqa: E731
    lost = _lost_note(log.meta)
    mid = n // 2
    overlap = 4 * make().output_average + _HALVES_OVERLAP
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:                                       # the child: the second half
        status = 1
        try:
            os.close(rfd)
            reply = json.dumps(_second_half(_loads(encoding, raw, mid - 1, n), make, lost,
                                            overlap)).encode()
            view = memoryview(reply)
            while view:
                view = view[os.write(wfd, view):]
            status = 0
        except BaseException:     # noqa: BLE001  (any failure: the parent checks in one process)
            pass
        finally:
            os._exit(status)
    os.close(wfd)
    first, reply, status = None, b"", 1
    try:
        try:
            first = _first_half(_loads(encoding, raw, 0, mid + overlap), mid, make, lost)
        except Exception:        # noqa: BLE001  (a tick that does not decode or lacks a field:
            first = None         # the one-process check gives its own message)
        if first is not None:
            with os.fdopen(rfd, "rb") as f:
                rfd = None
                reply = f.read()
    finally:
        if first is None or not reply:
            os.kill(pid, signal.SIGKILL)      # its answer is not needed (or this one was stopped)
        if rfd is not None:
            os.close(rfd)
        _, status = os.waitpid(pid, 0)
    if first is None or status != 0 or not reply:
        return None
    second = json.loads(reply)
    if second is None:
        return None
    res1, counts, snaps = first
    r = second["from"]
    if r:                      # the child took up after tick mid + r - 1: the same controller?
        if snaps[r - 1] != second["state"]:
            return None
        total = res1["ticks"] + counts[r - 1] + second["ticks"]
    else:
        total = res1["ticks"] + second["ticks"]
    return {"ok": True, "ticks": total, "controller": name, "first_difference": None,
            "clean_end": clean_end(log.meta), "gaps": res1["gaps"] + second["gaps"]}


#: ticks past the middle that the first half checks too, besides 4 x the output average: room for
#: ``_resume`` to find the tick it takes up from
_HALVES_OVERLAP = 64


def _loads(encoding: str, raw, lo: int, hi: int) -> list:
    """Decode the tick messages ``raw[lo:hi]``; None when they are not in sequence order."""
    with _collector_off():
        t = tickcodec.decode(encoding, raw[lo:hi], lo)
    seqs = [d["seq"] for d in t]
    return t if seqs == sorted(seqs) else None


def _contiguous(t) -> bool:
    return all(b["seq"] == a["seq"] + 1 for a, b in zip(t, t[1:]))


def _first_half(t, mid: int, make, lost: str):
    """This process's half of ``_verify_halves``: (result of ticks ``t[:mid]``, ACTIVE ticks checked
    after the middle up to each tick of the overlap, the controller after each of them), or None."""
    if t is None or not _contiguous(t[mid - 1:]):
        return None
    res, ctrl = _check(t[:mid], make, lost)
    if not res["ok"]:
        return None
    prev = t[mid - 1]["state"]
    counts, snaps, c = [], [], 0
    for d in t[mid:]:
        k, diff = _first_difference((d,), ctrl, prev)
        if diff is not None:
            return None
        prev = d["state"]
        c += k
        counts.append(c)
        snaps.append(_snapshot(ctrl))
    return res, counts, snaps


def _second_half(t, make, lost: str, overlap: int):
    """The child's half of ``_verify_halves`` over ``t`` = the ticks from the one before the middle:
    {"from": index after the middle where its check begins, "state": its controller there, "ticks",
    "gaps"}, or None."""
    if t is None or not _contiguous(t[:overlap + 1]):
        return None
    before, t = t[0], t[1:]
    if t[0]["state"] == 2 and before["state"] == 2:    # the middle of an ACTIVE stretch
        got = _resume(t, make)
        if got is None or not 1 <= got[0] <= overlap or got[0] >= len(t):
            return None
        r, ctrl = got
        state = _snapshot(ctrl)
        res, _ = _check(t, make, lost, first=(r, ctrl, 2))
    else:                      # the next ACTIVE tick resets the controller: nothing to take up
        r, state = 0, None
        res, _ = _check(t, make, lost, first=(0, make(), before["state"]))
    if not res["ok"]:
        return None
    return {"from": r, "state": state, "ticks": res["ticks"], "gaps": res["gaps"]}


def _snapshot(obj, depth: int = 0) -> list:
    """Every number a controller holds, bit for bit (floats as ``float.hex``), in attribute order,
    as JSON values: two controllers with equal snapshots step alike."""
    names = list(getattr(obj, "__dict__", ()))
    for cls in type(obj).__mro__:
        slots = getattr(cls, "__slots__", ())
        names += [slots] if isinstance(slots, str) else list(slots)
    return [[name, _value(getattr(obj, name, None), depth)] for name in names]


def _value(v, depth: int):
    if isinstance(v, float):
        return v.hex()
    if isinstance(v, complex):
        return [v.real.hex(), v.imag.hex()]
    if v is None or isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, (list, tuple)):
        return [_value(x, depth) for x in v]
    if depth < 3 and (hasattr(v, "__dict__") or hasattr(type(v), "__slots__")):
        return _snapshot(v, depth + 1)
    return type(v).__name__


def what_if(path, controller: str | None = None, config_file: str | None = None) -> dict:
    """Open-loop command differences with other gains, and the closed-loop ISE change."""
    from tdfh_rt.sim.scalar import simulate   # lazy: the simulator is kept off load and verify
    log = load(path)
    cfg, scen = _config_of(log)
    base_name = log.config["controller"]
    new_cfg = cfg
    if config_file:
        file_data = read_toml(config_file)
        config_only(file_data, source=str(config_file))   # valid on its own, as for run and sim
        new_cfg = validate_config(deep_merge(cfg.model_dump(mode="json"), file_data), source=str(config_file))
    new_name = controller or base_name
    ctrl = make_controller(new_name, new_cfg)
    sq = [0.0, 0.0]
    mx = [0.0, 0.0]
    n = 0
    for d, out in _run_open_loop(log.ticks, ctrl):
        if out is None:
            continue
        for i, key in enumerate(("u_theta", "u_psi")):
            diff = out[i] - d[key]
            sq[i] += diff * diff
            mx[i] = max(mx[i], abs(diff))
        n += 1
    open_loop = {"ticks": n,
                 "rms_diff_u_theta": math.sqrt(sq[0] / n) if n else None,
                 "rms_diff_u_psi": math.sqrt(sq[1] / n) if n else None,
                 "max_diff_u_theta": mx[0], "max_diff_u_psi": mx[1]}
    case = int(log.config.get("case", 1))
    seed = int(log.config.get("seed", 0))
    active = sum(1 for d in log.ticks if d["state"] == 2)
    duration = active * cfg.loop.period
    base = simulate(cfg, scen, case, base_name, seed=seed, duration=duration)
    new = simulate(new_cfg, scen, case, new_name, seed=seed, duration=duration)
    closed = {"duration_s": duration, "case": case,
              "ise_theta": {"logged_controller": base["ise_theta"], "new": new["ise_theta"]},
              "ise_psi": {"logged_controller": base["ise_psi"], "new": new["ise_psi"]}}
    return {"logged_controller": base_name, "controller": new_name,
            "config": str(config_file) if config_file else None,
            "open_loop": open_loop, "closed_loop_resim": closed}
