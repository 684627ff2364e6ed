"""One MCAP file per run, written in the sidecar process (never on the real-time path).

A sidecar consumer: takes batches of ring records, the run's config and metadata; gives a chunked,
CRC-checked MCAP file (``/tdfh/tick`` in ROS 1 binary, the records' bytes as the ring held them;
``/tdfh/events``, ``/tdfh/config`` and the Foxglove topics JSON with a JSON Schema) and a summary on
close. A write error raises ``LogStopped`` and stops only the logging. The channels, the crash safety
and why ROS 1 for the ticks are in docs/logging.md; the tick message is ``tdfh_rt.logs.ticks``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from operator import itemgetter, sub
from pathlib import Path

from tdfh_rt import __version__
from tdfh_rt import ipc
from tdfh_rt.states import FAILSAFE_REASONS
from tdfh_rt.logs import ticks
from tdfh_rt.logs.mcapwrite import LeanWriter
from tdfh_rt.logs.scan import writer_crcs
from tdfh_rt.logs.ticks import TICK_TOPIC  # noqa: F401  (its home was here)
from tdfh_rt.sidecar import foxglove as viz
from tdfh_rt.sidecar.process import SidecarError

EVENT_TOPIC = "/tdfh/events"
CONFIG_TOPIC = "/tdfh/config"
#: metadata record written when a run's log is finished; without it the run did not end cleanly
SUMMARY_META = "tdfh-rt-summary"
#: flags bit 8 of a JSON tick (the logs written before the binary ticks): a non-finite value was
#: written as null. A binary tick carries NaN and the infinities as they are and never sets it.
FLAG_NULLS = 256
LINK_EVENT_EVERY = 1.0     # s of loop time between two 'link' (lost MCU samples) events at most
#: zstd level of the log's chunks: level 1 compressed the ticks of a 150 s run twice as fast as
#: the library's default 3, and smaller (docs/logging.md)
ZSTD_LEVEL = 1
#: the loop puts the index of the failsafe reason (tdfh_rt.states.FAILSAFE_REASONS) in flags bits 10-15
REASON_SHIFT = 10
#: a batch of at least this many records is written in one go when nothing in it needs a check
#: (``McapLogger._quiet``); a smaller one record by record, which costs less for a few records (the
#: sidecar drains 4 or 5 records at a time at 1 kHz, up to 256 when the ring backs up, as lockstep)
BULK_MIN = 32

EVENT_SCHEMA = {"type": "object", "title": "tdfh.Event",
                "properties": {"t": {"type": "number"}, "seq": {"type": "integer"},
                               "kind": {"type": "string"}, "detail": {"type": "string"}}}
CONFIG_SCHEMA = {"type": "object", "title": "tdfh.Config",
                 "properties": {"config": {"type": "object"}, "scenario": {"type": "object"},
                                "controller": {"type": "string"}, "case": {"type": "integer"}}}


class LogStopped(Exception):
    """Logging had to stop (for example a full disk); the run goes on."""


_GIT: dict = {}


def _git_start() -> None:
    """Start ``git describe`` of the source tree (once per process: the tree does not change during
    a run); ``git_describe`` takes its answer."""
    if "proc" in _GIT or "text" in _GIT:
        return
    here = Path(__file__).resolve().parent.parent
    try:
        _GIT["proc"] = subprocess.Popen(["git", "-C", str(here), "describe", "--always", "--dirty", "--tags"],
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                        stdin=subprocess.DEVNULL, text=True)
    except (OSError, subprocess.SubprocessError):
        _GIT["text"] = f"v{__version__}"


def git_describe() -> str:
    """``git describe`` of the source tree when it is a checkout, else the package version."""
    if "text" not in _GIT:
        _git_start()
        proc = _GIT.pop("proc", None)
        text = ""
        if proc is not None:
            try:
                out, _ = proc.communicate(timeout=5)
                text = out.strip() if proc.returncode == 0 else ""
            except (OSError, subprocess.SubprocessError):
                proc.kill()
                proc.wait()
        _GIT["text"] = text or f"v{__version__}"
    return _GIT["text"]


def warm_up() -> None:
    """What a sidecar launched early does while the loop's process reads its config
    (``tdfh_rt.sidecar.launch``): start ``git describe``, a process of its own, whose
    answer the log's metadata takes when the log opens. Sidecar side."""
    _git_start()


def run_metadata(*, scenario: str, case: int, controller: str, backend: str, seed: int) -> dict:
    """The ``tdfh-rt`` metadata of a run's log. ``git`` is None here: ``git describe`` is a
    process of its own, run by the logger in the sidecar, off the loop's start-up."""
    return {"version": __version__, "git": None, "host": socket.gethostname(),
            "scenario": scenario, "case": str(case), "controller": controller, "backend": backend,
            "seed": str(seed), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def default_log_path(log_dir: str, scenario: str, controller: str, case: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(log_dir) / f"tdfh-{stamp}-{scenario}-{controller}-case{case}.mcap"


def rotate(log_dir: str | Path, keep_files: int, max_total_mb: float, protect: Path | None = None) -> list[Path]:
    """Delete the oldest ``*.mcap`` in ``log_dir`` beyond ``keep_files`` or ``max_total_mb``.
    Returns what was deleted. Lifecycle side (before the loop starts)."""
    d = Path(log_dir)
    files = sorted((p for p in d.glob("*.mcap") if p.is_file() and p != protect),
                   key=lambda p: p.stat().st_mtime)
    deleted = []
    total = sum(p.stat().st_size for p in files)
    while files and (len(files) > keep_files or total > max_total_mb * 1e6):
        victim = files.pop(0)
        total -= victim.stat().st_size
        try:
            victim.unlink()
            deleted.append(victim)
        except OSError:
            pass
    return deleted


class LogFileExists(SidecarError):
    """The run's log file exists and may not be replaced."""


def create_log_file(path, *, replace: bool, unique: bool):
    """Open the run's log file for writing; returns (file, path). Lifecycle side.

    ``replace`` truncates an existing file (``--force``). Otherwise the file must be new: with
    ``unique`` (auto-named logs) the name gets ``-2``, ``-3``... until it is, else LogFileExists.
    The file is created exclusively, so two daemons started at once never share a file."""
    p = Path(path)
    if replace:
        return open(p, "wb"), p
    for k in range(1, 10000 if unique else 2):
        cand = p if k == 1 else p.with_name(f"{p.stem}-{k}{p.suffix}")
        try:
            return open(cand, "xb"), cand
        except FileExistsError:
            continue
    raise LogFileExists(f"--log: '{p}' exists (the log of an earlier run); choose another name, "
                        "or add --force to overwrite it")


class McapLogger:
    """Sidecar consumer writing the run's MCAP file. ``consume`` and ``close`` run in the sidecar."""

    name = "mcap"

    def __init__(self, path: str, config: dict, metadata: dict, *, chunk_size: int = 256 * 1024,
                 compression: str = "zstd", flush_interval: float = 1.0, reasons=(),
                 replace: bool = True, unique: bool = False, period: float = 0.001) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise SidecarError(f"log compression {compression!r} (allowed: zstd, lz4, none)")
        self.reasons = tuple(reasons)
        self._f, p = create_log_file(path, replace=replace, unique=unique)
        self.path = str(p)
        self._created = not replace
        if compression == "lz4":
            from mcap.writer import CompressionType, Writer  # lazy: mcap, only for lz4 chunks
            # the data section's CRC lets ``log info`` see damage outside the chunks too
            self.w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.LZ4,
                            **writer_crcs(Writer))
        else:
            # the same file as mcap's Writer, a fifth of its cost per message (docs/logging.md)
            self.w = LeanWriter(self._f, chunk_size=chunk_size, compression=compression,
                                level=ZSTD_LEVEL)
        self.w.start(profile="", library=f"tdfh-rt {__version__}")
        tick = self.w.register_schema(ticks.SCHEMA_NAME, ticks.SCHEMA_ENCODING, ticks.msgdef().encode())
        ev = self.w.register_schema("tdfh.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        cf = self.w.register_schema("tdfh.Config", "jsonschema", json.dumps(CONFIG_SCHEMA).encode())
        self.ch_tick = self.w.register_channel(TICK_TOPIC, ticks.ROS1, tick)
        self.ch_event = self.w.register_channel(EVENT_TOPIC, "json", ev)
        self.ch_config = self.w.register_channel(CONFIG_TOPIC, "json", cf)
        self._viz_ch = {}
        for topic, (sname, schema, meta) in viz.topics(viz.decimation_for(period)).items():
            sid = self.w.register_schema(sname, "jsonschema", json.dumps(schema).encode())
            self._viz_ch[topic] = [self.w.register_channel(topic, "json", sid, metadata=meta), 0]
        if "git" in metadata and metadata["git"] is None:
            metadata = {**metadata, "git": git_describe()}
        self.w.add_metadata("tdfh-rt", {k: str(v) for k, v in metadata.items()})
        self.t0_ns = time.time_ns()
        self.viz = viz.VizTopics(self._viz_emit, period=period, t0_ns=self.t0_ns,
                                 reasons=self.reasons)
        self.w.add_message(self.ch_config, log_time=self.t0_ns, publish_time=self.t0_ns, sequence=0,
                           data=json.dumps(config, allow_nan=False).encode())
        self._flush_every = flush_interval
        self._next_flush = time.monotonic() + flush_interval
        self.messages = 0
        self.events = 0
        #: ticks written with a null: JSON ticks only (the logs before the binary ticks), so 0 here
        self.nulls = 0
        self.gaps = 0
        self.missing = 0
        self.skipped = 0          # jumps into a FLAG_OVERRUN record: the loop skipped late slots
        self.skipped_ticks = 0
        self._last_seq = None
        self._last_tloop = 0.0
        self._last_state = None
        self._state_names = tuple(ipc.STATE_NAMES)
        self._i_seq = ipc.FIELD_INDEX["seq"]
        self._i_state = ipc.FIELD_INDEX["state"]
        self._i_flags = ipc.FIELD_INDEX["flags"]
        self._i_tloop = ipc.FIELD_INDEX["t_loop"]
        self._i_sseq = ipc.FIELD_INDEX["sample_seq"]
        self.samples_lost = 0     # MCU samples the link lost (sample_seq jumps)
        self._lost_pending = 0    # ... not reported in a 'link' event yet
        self._lost_since = 0.0    # t_loop of the last 'link' event
        self._last_sseq = None
        self._get_seq = itemgetter(self._i_seq)
        self._get_state = itemgetter(self._i_state)
        self._get_sseq = itemgetter(self._i_sseq)
        self._get_tloop = itemgetter(self._i_tloop)
        #: the end of a tick's payload (``string state_name``) by state code
        self._tails: dict[int, bytes] = {}
        # the lean writer takes a run of ticks at once; mcap's Writer (lz4) one message a call
        self._bulk = isinstance(self.w, LeanWriter)
        self.stopped = ""
        self.stopped_t: float | None = None   # t_loop of the tick whose write failed
        self._event(0, 0.0, "log", f"logging to {os.path.basename(self.path)}")

    # ------------------------------------------------------------------ sidecar side
    def _viz_emit(self, topic: str, ns: int, data: bytes) -> None:
        ch = self._viz_ch[topic]
        self.w.add_message(ch[0], log_time=ns, publish_time=ns, sequence=ch[1], data=data)
        ch[1] += 1

    def _event(self, seq: int, t_loop: float, kind: str, detail: str) -> None:
        ns = self.t0_ns + int(t_loop * 1e9)
        self.w.add_message(self.ch_event, log_time=ns, publish_time=ns, sequence=self.events,
                           data=json.dumps({"t": t_loop, "seq": seq, "kind": kind, "detail": detail}).encode())
        self.events += 1

    def on_note(self, kind: str, detail: str) -> None:
        """A note from the sidecar (a command and its answer, a selection, a gain change): one
        ``/tdfh/events`` message at the latest tick's time. Sidecar side."""
        if self.stopped:
            return
        try:
            self._event(self._last_seq or 0, self._last_tloop, kind, detail)
            self.viz.note(kind, detail)
        except OSError as e:
            self.stopped = f"logging stopped: {e.strerror or e} ({self.path})"
            self.stopped_t = self._last_tloop
            raise LogStopped(self.stopped) from None

    def consume(self, records) -> None:
        if self.stopped:
            return
        try:
            self._consume(records)
            self.viz.feed(records)
        except OSError as e:
            self.stopped = f"logging stopped: {e.strerror or e} ({self.path})"
            self.stopped_t = self._last_tloop
            try:
                self._f.close()
            except OSError:
                pass
            raise LogStopped(self.stopped) from None

    def _tail(self, state: int) -> bytes:
        tail = self._tails.get(state)
        if tail is None:
            tail = self._tails[state] = ticks.name_tail(ticks.state_name(state))
        return tail

    def _consume(self, records) -> None:
        n = len(records)
        if n:
            raw = getattr(records, "raw", None)
            if raw is None or len(raw) != n * ipc.RECORD_SIZE:
                # a plain list (tests, the offline DirectSink): pack as the ring would have
                pack = ipc.RECORD_STRUCT.pack
                raw = b"".join([pack(*r) for r in records])
            seqs = self._quiet(records)
            if seqs is not None:
                self._ticks(records, raw, seqs)
            else:
                self._checked(records, raw)
        now = time.monotonic()
        if now >= self._next_flush:
            self.w.flush()
            self._next_flush = now + self._flush_every

    def _quiet(self, records) -> list | None:
        """The batch's sequence numbers when there is nothing in it for the checks of ``_checked``
        to do (the sequence goes on without a jump, the state is the last one, no MCU sample was
        lost, no 'link' event falls due), else None. Each test is the per-record one over the
        whole batch, in C loops."""
        if not self._bulk or len(records) < BULK_MIN:
            return None
        last_seq, last_state, last_sseq = self._last_seq, self._last_state, self._last_sseq
        seqs = list(map(self._get_seq, records))
        first = seqs[0]
        if last_seq is None or first != last_seq + 1 or seqs != list(range(first, first + len(seqs))):
            return None
        states = list(map(self._get_state, records))
        if states[0] != last_state or states.count(last_state) != len(states):
            return None
        if last_sseq is None:
            return None
        ss = list(map(self._get_sseq, records))
        steps = list(map(sub, ss, [last_sseq] + ss[:-1]))
        if min(steps) < 0 or max(steps) > 1:     # a jump, or a counter that wrapped: the records' own test
            return None
        if self._lost_pending and (max(map(self._get_tloop, records)) - self._lost_since
                                   >= LINK_EVENT_EVERY):
            return None
        return seqs

    def _ticks(self, records, raw, seqs) -> None:
        """Write a quiet batch (``_quiet``, which gave its sequence numbers): one state, so one
        name, and every record as it is."""
        n = len(records)
        tl = list(map(self._get_tloop, records))
        t0 = self.t0_ns
        times = [t0 + int(x * 1e9) for x in tl]
        self._last_seq = seqs[-1]
        self._last_sseq = self._get_sseq(records[-1])
        if seqs[-1] > 0xFFFFFFFF:
            seqs = [q & 0xFFFFFFFF for q in seqs]
        tail = self._tail(self._last_state)
        size = ipc.RECORD_SIZE
        w = self.w
        k = 0
        while k < n:
            m = min(n - k, w.room(size + len(tail)))
            self._last_tloop = tl[k + m - 1]      # a write that fails is dated by the chunk it closes
            w.add_records(self.ch_tick, times[k:k + m], seqs[k:k + m], raw[k * size:(k + m) * size],
                          size, tail)
            self.messages += m
            k += m

    def _checked(self, records, raw) -> None:
        """Each record's checks (drops, skipped slots, lost MCU samples, state changes and the
        failsafe reason) and its tick, one by one."""
        i_seq, i_state, i_flags, i_tloop, i_sseq = (self._i_seq, self._i_state, self._i_flags,
                                                    self._i_tloop, self._i_sseq)
        add = self.w.add_message
        ch = self.ch_tick
        t0 = self.t0_ns
        size = ipc.RECORD_SIZE
        state_names = self._state_names
        n_states = len(state_names)
        last_seq, last_sseq, last_state = self._last_seq, self._last_sseq, self._last_state
        tail = self._tail(last_state) if last_state is not None else b""
        try:
            for k, r in enumerate(records):
                seq = r[i_seq]
                t_loop = r[i_tloop]
                if last_seq is not None and seq != last_seq + 1:
                    n = seq - last_seq - 1
                    if n > 0 and r[i_flags] & ipc.FLAG_OVERRUN:
                        # the loop woke late and skipped these slots: no tick ran, nothing is missing
                        self.skipped += 1
                        self.skipped_ticks += n
                        self._event(seq, t_loop, "overrun", f"{n} slot(s) skipped after a late wake")
                    else:
                        self.gaps += 1
                        self.missing += n
                        self._event(seq, t_loop, "drop", f"{n} record(s) missing")
                last_seq = seq
                self._last_tloop = t_loop
                ss = r[i_sseq]
                if last_sseq is not None and ss != last_sseq:
                    d = (ss - last_sseq) & 0xFFFFFFFF
                    if 1 < d < 0x10000:          # not a restart of the MCU's counters
                        self._lost_pending += d - 1
                        self.samples_lost += d - 1
                last_sseq = ss
                if self._lost_pending and t_loop - self._lost_since >= LINK_EVENT_EVERY:
                    self._link_event(seq, t_loop)
                state = r[i_state]
                if state != last_state:
                    name = state_names[state] if state < n_states else str(state)
                    if state == ipc.STATE_FAILSAFE:
                        code = r[i_flags] >> REASON_SHIFT
                        why = self.reasons[code] if 0 < code < len(self.reasons) else "unknown"
                        self._event(seq, t_loop, "failsafe", why)
                    self._event(seq, t_loop, "state", name)
                    last_state = state
                    tail = self._tail(state)
                ns = t0 + int(t_loop * 1e9)
                add(ch, log_time=ns, publish_time=ns, sequence=seq & 0xFFFFFFFF,
                    data=raw[k * size:(k + 1) * size] + tail)
                self.messages += 1
        finally:
            self._last_seq, self._last_sseq, self._last_state = last_seq, last_sseq, last_state

    def _link_event(self, seq: int, t_loop: float) -> None:
        """MCU samples lost since the last such event, with the run's total. Sidecar side."""
        self._event(seq, t_loop, "link", f"{self._lost_pending} MCU sample(s) lost in the last "
                    f"{t_loop - self._lost_since:.1f} s ({self.samples_lost} in the run)")
        self._lost_pending = 0
        self._lost_since = t_loop

    def discard(self) -> None:
        """The run was refused before its first tick: close the file and remove it if this logger
        created it (a refused start writes nothing). Sidecar side."""
        try:
            self._f.close()
        except OSError:
            pass
        if self._created:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        self.stopped = "discarded: the run was refused"

    def close(self) -> dict:
        out = {"path": self.path, "messages": self.messages, "events": self.events, "gaps": self.gaps,
               "missing": self.missing, "skipped": self.skipped, "skipped_ticks": self.skipped_ticks,
               "nulls": self.nulls, "samples_lost": self.samples_lost, "stopped": self.stopped,
               "stopped_t": self.stopped_t}
        if self.stopped:
            return out
        try:
            if self._lost_pending:
                self._link_event(self._last_seq or 0, self._last_tloop)
            self.viz.finish()
            self._event(self._last_seq or 0, self._last_tloop, "log", "logging finished")
            self.w.add_metadata(SUMMARY_META, {k: str(v) for k, v in out.items()})
            self.w.finish()
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
        except OSError as e:
            out["stopped"] = f"logging stopped at finish: {e.strerror or e}"
            out["stopped_t"] = self._last_tloop
        try:
            out["bytes"] = os.path.getsize(self.path)
        except OSError:
            pass
        return out


def logger_spec(path, cfg, scen, *, controller, case, backend, seed, lockstep,
                excitation=None, replace=True, unique=False, reasons=FAILSAFE_REASONS) -> tuple:
    """The sidecar consumer spec of the MCAP logger (``replace``/``unique``: see ``create_log_file``;
    ``reasons``: the failsafe reason names, by number). Lifecycle side."""
    meta = run_metadata(scenario=scen.name, case=case, controller=controller, backend=backend,
                        seed=seed)
    meta["lockstep"] = str(bool(lockstep))
    config = {"config": cfg.model_dump(mode="json"), "scenario": scen.model_dump(mode="json"),
              "controller": controller, "case": case, "seed": seed, "backend": backend,
              "lockstep": bool(lockstep), "excitation": excitation}
    return ("tdfh_rt.sidecar.mcaplog:McapLogger",
            {"path": str(path), "config": config, "metadata": meta,
             "chunk_size": cfg.daemon.log_chunk_kib * 1024, "reasons": list(reasons),
             "replace": bool(replace), "unique": bool(unique), "period": cfg.loop.period})
