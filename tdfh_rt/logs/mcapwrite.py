"""A lean MCAP writer for the run log (lifecycle side: the sidecar's logger, never the 1 kHz loop).

The same file as ``mcap.writer.Writer`` writes with chunking, every index, statistics, summary
offsets, chunk CRCs and the data section's CRC: for the same calls and the same zstd level the
bytes are identical (tested against the library). It keeps only the calls the logger makes
(``start``, ``register_schema``, ``register_channel``, ``add_message``, ``add_metadata``,
``flush``, ``finish``; and ``add_records``, a run of messages at once) and does each message with
one ``struct`` pack into a ``bytearray``: the library builds a record object and packs every field
apart, about 5 times the cost, and the logger writes 1000 messages a second (docs/logging.md, "Why
this writer").
"""

from __future__ import annotations

import struct
import zlib
from itertools import chain, repeat

from tdfh_rt.logs.scan import (CHANNEL, CHUNK, CHUNK_INDEX, DATA_END, FOOTER, HEADER, MAGIC,
                               MESSAGE, MESSAGE_INDEX, METADATA, METADATA_INDEX, SCHEMA,
                               STATISTICS, SUMMARY_OFFSET)

ATTACHMENT_INDEX = 10
_MSG = struct.Struct("<BQHIQQ").pack        # opcode, length, channel, sequence, log time, publish time
_MSG_HEAD_SIZE = struct.calcsize("<BQHIQQ")
_REC = struct.Struct("<BQ").pack
_U16 = struct.Struct("<H").pack
_U32 = struct.Struct("<I").pack
_U64 = struct.Struct("<Q").pack


def _str(s: str) -> bytes:
    b = s.encode()
    return _U32(len(b)) + b


def _map(d: dict) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in d.items())
    return _U32(len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return _REC(op, len(body)) + body


class LeanWriter:
    """``Writer(stream, chunk_size=, compression="zstd"|"none", level=3)``: see the module text.
    ``compression`` "zstd" uses ``level`` (the library's ``zstandard.compress`` default is 3)."""

    def __init__(self, stream, *, chunk_size: int = 1024 * 1024, compression: str = "zstd",
                 level: int = 3) -> None:
        if compression not in ("zstd", "none"):
            raise ValueError(f"compression {compression!r} (allowed: zstd, none)")
        self._f = stream
        self._chunk_size = chunk_size
        self._comp = "zstd" if compression == "zstd" else ""
        if self._comp:
            import zstandard  # lazy: the sidecar's logger only
            self._zstd = zstandard.ZstdCompressor(level=level).compress
        self._pos = 0                 # bytes written to the stream
        self._crc = 0                 # of the data section so far
        self._buf = bytearray()       # the chunk being built
        self._idx: dict[int, list] = {}   # channel -> [log_time, offset, ...] in this chunk
        self._n_chunk = 0             # messages in this chunk
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._messages = 0
        self._t_start = self._t_end = 0
        self._chunk_indexes: list[bytes] = []
        self._meta_indexes: list[bytes] = []
        self._chunks = 0
        self._metadata = 0

    def _write(self, data) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._f.write(data)
        self._pos += len(data)

    def start(self, profile: str = "", library: str = "") -> None:
        self._write(MAGIC + _record(HEADER, _str(profile) + _str(library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = _record(SCHEMA, _U16(sid) + _str(name) + _str(encoding) + _U32(len(data)) + data)
        self._schemas.append(rec)
        self._buf += rec
        self._maybe_finalize()
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict | None = None) -> int:
        cid = len(self._channels) + 1
        rec = _record(CHANNEL, _U16(cid) + _U16(schema_id) + _str(topic) + _str(message_encoding)
                      + _map(metadata or {}))
        self._channels.append(rec)
        self._buf += rec
        self._maybe_finalize()
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """One message into the chunk being built. Lifecycle side (the sidecar, per record)."""
        buf = self._buf
        idx = self._idx.get(channel_id)
        if idx is None:
            idx = self._idx[channel_id] = []
        idx.append(log_time)
        idx.append(len(buf))
        buf += _MSG(MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        buf += data
        self._n_chunk += 1
        if len(buf) > self._chunk_size:
            self._finalize()

    def room(self, size: int) -> int:
        """How many messages of ``size`` data bytes ``add_message`` takes before one of them
        closes the chunk being built (that one included)."""
        free = self._chunk_size - len(self._buf)
        return free // (_MSG_HEAD_SIZE + size) + 1 if free >= 0 else 1

    def add_records(self, channel_id: int, log_times, sequences, block, size: int,
                    tail: bytes = b"") -> None:
        """``len(log_times)`` messages on one channel, publish time = log time, message k's data
        ``block[k * size:(k + 1) * size] + tail``: the same bytes as ``add_message`` for each, a
        few C loops instead of a Python call per message (the logger's ticks: a batch of ring
        records and the state's name). Lifecycle side."""
        n = len(log_times)
        length = 22 + size + len(tail)
        step = 9 + length
        mv = memoryview(block)
        k = 0
        while k < n:
            m = min(n - k, self.room(size + len(tail)))
            buf = self._buf
            at = len(buf)
            times = log_times[k:k + m]
            heads = map(_MSG, repeat(MESSAGE, m), repeat(length, m), repeat(channel_id, m),
                        sequences[k:k + m], times, times)
            datas = [mv[o:o + size] for o in range(k * size, (k + m) * size, size)]
            buf += b"".join(chain.from_iterable(zip(heads, datas, repeat(tail, m))))
            idx = self._idx.get(channel_id)
            if idx is None:
                idx = self._idx[channel_id] = []
            idx.extend(chain.from_iterable(zip(times, range(at, at + m * step, step))))
            self._n_chunk += m
            k += m
            if len(buf) > self._chunk_size:
                self._finalize()

    def add_metadata(self, name: str, data: dict) -> None:
        rec = _record(METADATA, _str(name) + _map(data))
        self._meta_indexes.append(_record(METADATA_INDEX, _U64(self._pos) + _U64(len(rec)) + _str(name)))
        self._metadata += 1
        self._write(rec)

    def flush(self) -> None:
        """Finish the chunk in progress (if it has messages) and flush the stream."""
        self._finalize()
        self._f.flush()

    def _maybe_finalize(self) -> None:
        if len(self._buf) > self._chunk_size:
            self._finalize()

    def _finalize(self) -> None:
        if not self._n_chunk:
            return
        raw = bytes(self._buf)
        data = self._zstd(raw) if self._comp else raw
        starts, ends = [], []
        counts = self._counts
        for cid, idx in self._idx.items():
            times = idx[0::2]
            starts.append(min(times))
            ends.append(max(times))
            counts[cid] = counts.get(cid, 0) + len(times)
        t0, t1 = min(starts), max(ends)
        if self._messages == 0:
            self._t_start = t0
        else:
            self._t_start = min(self._t_start, t0)
        self._t_end = max(self._t_end, t1)
        self._messages += self._n_chunk
        self._chunks += 1
        chunk = _record(CHUNK, _U64(t0) + _U64(t1) + _U64(len(raw)) + _U32(zlib.crc32(raw))
                        + _str(self._comp) + _U64(len(data)) + data)
        chunk_at = self._pos
        self._write(chunk)
        index_at = self._pos
        offsets = []
        parts = []
        n = 0
        for cid, idx in self._idx.items():
            offsets.append(_U16(cid) + _U64(index_at + n))
            rec = _record(MESSAGE_INDEX, _U16(cid) + _U32(8 * len(idx))
                          + struct.pack(f"<{len(idx)}Q", *idx))
            parts.append(rec)
            n += len(rec)
        self._write(b"".join(parts))
        self._chunk_indexes.append(_record(
            CHUNK_INDEX, _U64(t0) + _U64(t1) + _U64(chunk_at) + _U64(len(chunk))
            + _U32(10 * len(offsets)) + b"".join(offsets) + _U64(n) + _str(self._comp)
            + _U64(len(data)) + _U64(len(raw))))
        self._buf = bytearray()
        self._idx = {}
        self._n_chunk = 0

    def finish(self) -> None:
        """The last chunk, DataEnd, the summary, the footer and the closing magic. Does not close
        the stream."""
        self._finalize()
        self._write(_record(DATA_END, _U32(self._crc)))
        start = self._pos
        groups = []
        out = bytearray()

        def group(op, records):
            at = start + len(out)
            for r in records:
                out.extend(r)
            groups.append(_record(SUMMARY_OFFSET, bytes([op]) + _U64(at) + _U64(start + len(out) - at)))

        group(SCHEMA, self._schemas)
        group(CHANNEL, self._channels)
        counts = b"".join(_U16(c) + _U64(k) for c, k in self._counts.items())
        group(STATISTICS, [_record(STATISTICS, _U64(self._messages) + _U16(len(self._schemas))
                                   + _U32(len(self._channels)) + _U32(0) + _U32(self._metadata)
                                   + _U32(self._chunks) + _U64(self._t_start) + _U64(self._t_end)
                                   + _U32(len(counts)) + counts)])
        group(CHUNK_INDEX, self._chunk_indexes)
        group(ATTACHMENT_INDEX, [])
        group(METADATA_INDEX, self._meta_indexes)
        offsets_at = start + len(out)
        for g in groups:
            out.extend(g)
        summary_start = start if out else 0
        crc = zlib.crc32(out)
        crc = zlib.crc32(struct.pack("<BQQQ", FOOTER, 20, summary_start, offsets_at), crc)
        self._f.write(out)
        self._f.write(_record(FOOTER, _U64(summary_start) + _U64(offsets_at) + _U32(crc)) + MAGIC)
