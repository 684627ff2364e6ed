"""Reading an MCAP file record by record, damaged or not (lifecycle side; never in the 1 kHz loop).

Takes the bytes of an MCAP file, finished or not; gives every intact chunk and its messages in file
order, the damaged stretches with their byte offsets, and the data and summary CRC checks, skipping a
damaged record and resynchronising on the next one that parses exactly (the mcap library stops at the
first bad byte). ``log info``, ``log recover`` and ``tdfh_rt.logs.reader.load`` use it. See
docs/logging.md (section "Reading logs").
"""

from __future__ import annotations

import inspect
import mmap
import struct
import zlib
from dataclasses import dataclass, field

MAGIC = b"\x89MCAP0\r\n"
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX, CHUNK_INDEX = 1, 2, 3, 4, 5, 6, 7, 8
ATTACHMENT, ATTACHMENT_INDEX, STATISTICS, METADATA, METADATA_INDEX, SUMMARY_OFFSET, DATA_END = range(9, 16)
#: opcode byte + uint64 length
_REC = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")          # start, end, uncompressed size, uncompressed crc
_MSG_HEAD = struct.Struct("<HIQQ")            # channel id, sequence, log time, publish time
_MSG_REC = struct.Struct("<BQHIQQ")           # a whole Message record's head: opcode, length, _MSG_HEAD
_FOOTER_LEN = 9 + 20                          # Footer record: summary_start, summary_offset_start, crc
#: records the walk may resynchronise on (each is checked to parse exactly)
_RESYNC = (CHUNK, MESSAGE_INDEX, METADATA, DATA_END)


class ScanError(ValueError):
    """A record that does not parse; ``offset`` is where in the file."""

    def __init__(self, offset: int, what: str) -> None:
        super().__init__(what)
        self.offset = offset
        self.what = what


@dataclass
class Damage:
    offset: int           # byte offset of the damaged record (or of the cut)
    length: int           # bytes skipped
    what: str             # what was wrong, for the operator
    chunk: bool = False   # a chunk (with its messages) was lost
    start_ns: int | None = None   # the time span a damaged chunk's header claims, when readable
    end_ns: int | None = None


@dataclass
class Scan:
    """What a walk through a file found. ``messages`` are (channel_id, sequence, log_time,
    publish_time, data) of the intact chunks, in file order; ``before_damage[i]`` is how many of
    them came before ``damage[i]``."""

    size: int
    schemas: dict = field(default_factory=dict)     # id -> (name, encoding, data)
    channels: dict = field(default_factory=dict)    # id -> (topic, message_encoding, schema_id, metadata)
    messages: list = field(default_factory=list)
    metadata: list = field(default_factory=list)    # (name, dict)
    damage: list = field(default_factory=list)
    before_damage: list = field(default_factory=list)
    n_messages: int = 0         # messages of the intact chunks (also when a sink took them)
    chunks: int = 0
    chunks_ok: int = 0
    finished: bool = False      # a valid Footer and the closing magic
    data_crc: str = "absent"    # "ok", "bad", "absent" (no DataEnd, or a zero CRC)
    summary_crc: str = "absent"
    summary_channels: dict = field(default_factory=dict)
    summary_schemas: dict = field(default_factory=dict)
    magic_ok: bool = True
    sink: object = None
    data_end: bool = False      # the walk reached the DataEnd record: the data section is whole
    unchecked: int = 0          # intact-looking chunks that carry no CRC (their messages are unverified)

    @property
    def intact(self) -> bool:
        return (self.magic_ok and self.finished and not self.damage and self.data_crc != "bad"
                and self.summary_crc != "bad")


# ------------------------------------------------------------------------------- record content

def _bytes4(b, o: int, end: int) -> tuple[bytes, int]:
    """A uint32-length-prefixed field at ``o`` of a record ending at ``end``; (bytes, next offset)."""
    if o + 4 > end:
        raise ValueError("length past the record")
    (n,) = struct.unpack_from("<I", b, o)
    o += 4
    if o + n > end:
        raise ValueError("data past the record")
    return bytes(b[o:o + n]), o + n


def _str(b, o: int, end: int) -> tuple[str, int]:
    raw, o = _bytes4(b, o, end)
    return raw.decode("utf-8"), o    # UnicodeDecodeError is a ValueError


def _map(b, o: int, end: int) -> tuple[dict, int]:
    if o + 4 > end:
        raise ValueError("map length past the record")
    (n,) = struct.unpack_from("<I", b, o)
    o += 4
    stop = o + n
    if stop > end:
        raise ValueError("map past the record")
    out = {}
    while o < stop:
        k, o = _str(b, o, stop)
        v, o = _str(b, o, stop)
        out[k] = v
    return out, o


def _schema(b, o: int, end: int):
    if o + 2 > end:
        raise ValueError("schema id past the record")
    (sid,) = struct.unpack_from("<H", b, o)
    name, o = _str(b, o + 2, end)
    enc, o = _str(b, o, end)
    data, o = _bytes4(b, o, end)
    if o != end:
        raise ValueError("schema record length does not match its content")
    return sid, (name, enc, data)


def _channel(b, o: int, end: int):
    if o + 4 > end:
        raise ValueError("channel ids past the record")
    cid, sid = struct.unpack_from("<HH", b, o)
    topic, o = _str(b, o + 4, end)
    enc, o = _str(b, o, end)
    meta, o = _map(b, o, end)
    if o != end:
        raise ValueError("channel record length does not match its content")
    return cid, (topic, enc, sid, meta)


def _metadata(b, o: int, end: int):
    name, o = _str(b, o, end)
    meta, o = _map(b, o, end)
    if o != end:
        raise ValueError("metadata record length does not match its content")
    return name, meta


def _chunk_parts(b, o: int, end: int):
    """The header fields and the records slice of a Chunk whose content is b[o:end]."""
    if o + _CHUNK_HEAD.size > end:
        raise ValueError("chunk header past the record")
    start, stop, usize, crc = _CHUNK_HEAD.unpack_from(b, o)
    comp, q = _str(b, o + _CHUNK_HEAD.size, end)
    if comp not in ("", "zstd", "lz4"):
        raise ValueError(f"unknown chunk compression {comp[:20]!r}")
    if q + 8 > end:
        raise ValueError("chunk records length past the record")
    (n,) = struct.unpack_from("<Q", b, q)
    q += 8
    if q + n != end:
        raise ValueError("chunk records length does not match the record length")
    return start, stop, usize, crc, comp, q, end


def _decompress(comp: str, data: bytes, usize: int) -> bytes:
    if comp == "zstd":
        import zstandard  # lazy: optional, only for zstd chunks
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    if comp == "lz4":
        import lz4.frame  # lazy: optional, only for lz4 chunks
        return lz4.frame.decompress(data)
    return data


def _chunk(b, o: int, end: int, records: bool = True):
    """Decompress and check one chunk; returns (start, end, messages, schemas and channels) or
    raises ValueError. With
    ``records=False`` a chunk whose CRC matches is not parsed further (it holds what was written)."""
    start, stop, usize, crc, comp, q, e = _chunk_parts(b, o, end)
    if usize > 1 << 31:
        raise ValueError(f"uncompressed size {usize} is not plausible")
    try:
        raw = _decompress(comp, bytes(b[q:e]), usize)
    except Exception as ex:  # zstandard.ZstdError, lz4's RuntimeError: the compressed bytes are damaged
        raise ValueError(f"{comp} data does not decompress ({type(ex).__name__})") from None
    if len(raw) != usize:
        raise ValueError(f"decompresses to {len(raw)} bytes, the header says {usize}")
    if crc and zlib.crc32(raw) != crc:
        raise ValueError("CRC mismatch")
    if crc and not records:
        return start, stop, [], []
    msgs = []          # (channel id, sequence, log time, publish time, data), in file order
    others = []        # (opcode, parsed) of the schemas and channels
    take = msgs.append
    head = _MSG_REC.unpack_from
    hsize = _MSG_REC.size
    p, n = 0, len(raw)
    while p < n:
        if raw[p] == MESSAGE and p + hsize <= n:     # the common record: one unpack
            _, ln, cid, seq, lt, pt = head(raw, p)
            stop_r = p + 9 + ln
            if ln < _MSG_HEAD.size:
                raise ValueError("a message record is too short")
            if stop_r > n:
                raise ValueError("a record inside the chunk runs past it")
            take((cid, seq, lt, pt, raw[p + hsize:stop_r]))
            p = stop_r
            continue
        if p + 9 > n:
            raise ValueError("a record inside the chunk is cut")
        op, ln = _REC.unpack_from(raw, p)
        p += 9
        if p + ln > n:
            raise ValueError("a record inside the chunk runs past it")
        stop_r = p + ln
        if op == MESSAGE:
            raise ValueError("a message record is too short")
        if op == SCHEMA:
            others.append((SCHEMA, _schema(raw, p, stop_r)))
        elif op == CHANNEL:
            others.append((CHANNEL, _channel(raw, p, stop_r)))
        p = stop_r
    return start, stop, msgs, others


def _exact(b, op: int, o: int, end: int):
    """Parse a top-level record's content exactly (for resynchronising); raises ValueError."""
    if op == CHUNK:
        return _chunk(b, o, end, False)
    if op == METADATA:
        return _metadata(b, o, end)
    if op == DATA_END:
        if end - o != 4:
            raise ValueError("DataEnd length")
        return None
    if op == MESSAGE_INDEX:
        if end - o < 6:
            raise ValueError("MessageIndex too short")
        (n,) = struct.unpack_from("<I", b, o + 2)
        if o + 6 + n != end or n % 16:
            raise ValueError("MessageIndex length")
        return None
    raise ValueError(f"opcode {op}")


# ------------------------------------------------------------------------------------ the walk

def _footer(tail, n: int):
    """(summary_start, summary_crc) of a valid Footer and closing magic at the end of a file of
    ``n`` bytes whose last bytes are ``tail``, else None."""
    k = 8 + _FOOTER_LEN + 8
    if n < k or len(tail) < _FOOTER_LEN + 8 or bytes(tail[-8:]) != MAGIC:
        return None
    o = len(tail) - 8 - _FOOTER_LEN
    op, ln = _REC.unpack_from(tail, o)
    if op != FOOTER or ln != 20:
        return None
    start, _, crc = struct.unpack_from("<QQI", tail, o + 9)
    if start and not (8 <= start <= n - 8 - _FOOTER_LEN):
        return None
    return start, crc


def _resync(b, pos: int, limit: int) -> int:
    """The next offset after ``pos`` where a record of ``_RESYNC`` parses exactly, else ``limit``."""
    q = pos + 1
    while q + 9 <= limit:
        # the nearest candidate opcode byte
        nxt = min((i for i in (b.find(bytes([op]), q, limit) for op in _RESYNC) if i >= 0), default=-1)
        if nxt < 0 or nxt + 9 > limit:
            return limit
        op, ln = _REC.unpack_from(b, nxt)
        if nxt + 9 + ln <= limit:
            try:
                _exact(b, op, nxt + 9, nxt + 9 + ln)
                return nxt
            except (ValueError, struct.error):
                pass
        q = nxt + 1
    return limit


def _next_after(b, end: int, limit: int) -> int:
    """``end`` when a record whose own framing held (its length led within the data) is followed
    there by one of ``_RESYNC`` that parses exactly, or by the data's end; else 0. The walk goes
    on there rather than searching byte by byte from inside the damaged record."""
    if end == limit:
        return end
    if end + 9 > limit:
        return 0
    op, ln = _REC.unpack_from(b, end)
    if op not in _RESYNC or end + 9 + ln > limit:
        return 0
    try:
        _exact(b, op, end + 9, end + 9 + ln)
    except (ValueError, struct.error):
        return 0
    return end


def scan(data, messages: bool = True, sink=None) -> Scan:
    """Walk ``data`` (a whole MCAP file: bytes or an mmap) and return what is intact and what is
    damaged. With ``messages=False`` (a check only) the messages of chunks whose CRC matches are not
    collected. With ``sink``, ``sink(scan, messages)`` takes the messages of each intact chunk as it
    is read, in file order, instead of ``scan.messages`` (a long file is never all in memory); the
    schemas and channels of that chunk are in ``scan`` by then."""
    b = memoryview(data)
    n = len(data)
    s = Scan(size=n)
    s.sink = sink
    if n < 8 or bytes(b[:8]) != MAGIC:
        s.magic_ok = False
    foot = _footer(data, n)
    limit = n           # where the data section can end at the latest
    if foot is not None:
        s.finished = True
        summary_start, summary_crc = foot
        foot_at = n - 8 - _FOOTER_LEN
        if summary_start:
            limit = summary_start
            if summary_crc:
                got = zlib.crc32(b[summary_start:foot_at + 9 + 16])
                s.summary_crc = "ok" if got == summary_crc else "bad"
            if s.summary_crc == "bad":
                limit = foot_at     # summary_start itself may be the damaged field
            else:
                _read_summary(s, b, summary_start, foot_at)
        else:
            limit = foot_at
    pos = 8
    data_end_seen = False
    while pos < limit:
        if pos + 9 > limit:
            _damaged(s, pos, limit - pos, f"{limit - pos} byte(s) that cannot hold a record (cut)")
            break
        op, ln = _REC.unpack_from(b, pos)
        body, end = pos + 9, pos + 9 + ln
        if end > limit or op == 0 or op > DATA_END:
            nxt = _resync(data, pos, limit)
            if op == CHUNK and nxt >= limit and end > limit:
                _cut_chunk(s, b, pos, limit)      # the last chunk, cut short
                break
            why = (f"record (opcode {op}) of {ln} bytes runs past the end of the data" if end > limit
                   else f"unknown opcode {op}")
            if op == CHUNK:
                s.chunks += 1
                start, stop = _span(b, body, limit)
                _damaged(s, pos, nxt - pos, f"chunk: {why}", chunk=True, start_ns=start, end_ns=stop)
            else:
                _damaged(s, pos, nxt - pos, why)
            pos = nxt
            continue
        try:
            if op == CHUNK:
                s.chunks += 1
                _, _, msgs, others = _chunk(b, body, end, messages)
                if not _CHUNK_HEAD.unpack_from(b, body)[3]:
                    s.unchecked += 1
                _take(s, msgs, others)
                s.chunks_ok += 1
            elif op == METADATA:
                s.metadata.append(_metadata(b, body, end))
            elif op == SCHEMA:
                sid, val = _schema(b, body, end)
                s.schemas.setdefault(sid, val)
            elif op == CHANNEL:
                cid, val = _channel(b, body, end)
                s.channels.setdefault(cid, val)
            elif op == MESSAGE:
                if ln < _MSG_HEAD.size:
                    raise ValueError("a message record is too short")
                if s.chunks:
                    # a chunked file has only indexes between its chunks: this is most likely a
                    # MessageIndex whose opcode byte flipped (7 -> 5), its entries read as a message
                    raise ValueError("a message record between chunks (a chunked file keeps every "
                                     "message in its chunks)")
                cid, seq, lt, pt = _MSG_HEAD.unpack_from(b, body)
                _take(s, [(cid, seq, lt, pt, bytes(b[body + _MSG_HEAD.size:end]))], ())
            elif op == DATA_END:
                if ln != 4:
                    raise ValueError("DataEnd length")
                (crc,) = struct.unpack_from("<I", b, body)
                if crc:
                    s.data_crc = "ok" if zlib.crc32(b[:pos]) == crc else "bad"
                data_end_seen = True
                pos = end
                break
        except (ValueError, struct.error) as e:
            nxt = _next_after(data, end, limit) or _resync(data, pos, limit)
            if op == CHUNK:
                start, stop = _span(b, body, end)
                _damaged(s, pos, nxt - pos, f"chunk: {e}", chunk=True, start_ns=start, end_ns=stop)
            else:
                _damaged(s, pos, nxt - pos, f"record (opcode {op}): {e}")
            pos = nxt
            continue
        pos = end
    s.data_end = data_end_seen
    if s.finished and not data_end_seen and not s.damage:
        _damaged(s, pos, 0, "no DataEnd record before the summary")
    return s


def _span(b, o: int, end: int):
    try:
        start, stop, *_ = _CHUNK_HEAD.unpack_from(b, o)
        return (start, stop) if o + _CHUNK_HEAD.size <= end and start <= stop else (None, None)
    except struct.error:
        return None, None


def _cut_chunk(s: Scan, b, pos: int, limit: int) -> None:
    s.chunks += 1
    start, stop = _span(b, pos + 9, limit)
    _damaged(s, pos, limit - pos, "the file ends inside a chunk (cut)", chunk=True,
             start_ns=start, end_ns=stop)


def _damaged(s: Scan, pos: int, length: int, what: str, **kw) -> None:
    s.damage.append(Damage(pos, length, what, **kw))
    s.before_damage.append(s.n_messages)


def _take(s: Scan, msgs: list, others) -> None:
    for op, val in others:
        if op == SCHEMA:
            s.schemas.setdefault(val[0], val[1])
        else:
            s.channels.setdefault(val[0], val[1])
    s.n_messages += len(msgs)
    if s.sink is not None:
        if msgs:
            s.sink(s, msgs)
    else:
        s.messages.extend(msgs)


def _read_summary(s: Scan, b, start: int, stop: int) -> None:
    """Schemas and channels of the summary section (they stand in for those of a lost first chunk)."""
    pos = start
    try:
        while pos + 9 <= stop:
            op, ln = _REC.unpack_from(b, pos)
            end = pos + 9 + ln
            if end > stop:
                return
            if op == SCHEMA:
                sid, val = _schema(b, pos + 9, end)
                s.summary_schemas[sid] = val
            elif op == CHANNEL:
                cid, val = _channel(b, pos + 9, end)
                s.summary_channels[cid] = val
            pos = end
    except (ValueError, struct.error):
        return


def footer_of(f):
    """``_footer`` of an open binary file, reading only its last bytes."""
    n = f.seek(0, 2)
    f.seek(max(0, n - (_FOOTER_LEN + 8)))
    return _footer(f.read(), n)


def writer_crcs(writer_cls) -> dict:
    """Writer options that add the data section's CRC (DataEnd), when this mcap release has them."""
    try:
        ok = "enable_data_crcs" in inspect.signature(writer_cls).parameters
    except (TypeError, ValueError):
        ok = False
    return {"enable_data_crcs": True} if ok else {}


def read(path, messages: bool = True, sink=None) -> Scan:
    """Scan the file at ``path`` (mapped into memory, not read into it)."""
    with open(path, "rb") as f:
        try:
            m = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:        # an empty file cannot be mapped
            return scan(b"", messages, sink)
        try:
            return scan(m, messages, sink)
        finally:
            try:
                m.close()
            except BufferError:   # a view of it is still alive: the collector closes it
                pass
