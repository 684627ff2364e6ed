"""The single-producer single-consumer ring in POSIX shared memory that carries the per-tick records
out of the loop, and the shared-memory plumbing it shares with the mailbox (``ShmBlock``, ``SharedBlock``,
removing a dead daemon's blocks). ``RecordRing.push`` is real-time side
(one copy into a slot; a full ring counts the record as dropped, the loop never waits); creating,
attaching and closing are lifecycle side. The memory layout and the ordering argument:
docs/ipc.md.
"""

from __future__ import annotations

import mmap
import operator
import os
import re
import stat
import struct

import _posixshmem  # the shm_open/shm_unlink of the standard library's SharedMemory (POSIX CPython)

from tdfh_rt.ipc.layout import FIELD_NAMES, LAYOUT_CRC, RECORD_SIZE, RECORD_STRUCT


class ShmBlock:
    """A named POSIX shared-memory block mapped into this process: ``name``, ``size``, ``buf`` (a
    writable memoryview of the mapping), ``close`` and ``unlink``. Lifecycle side.

    It is the standard library's ``multiprocessing.shared_memory.SharedMemory`` without its resource
    tracker: that one started a second Python interpreter (the tracker) at every daemon start, on
    the two cores the start-up needs, imported 12 ms of ``multiprocessing`` into both processes,
    registered a block that a process merely attached to (Python < 3.13: it would unlink it at its
    exit), and printed a "leaked shared_memory objects" warning after a ``kill -9``. Only the
    creator owns a block here: it unlinks it at its close; the blocks of a daemon that died
    without that are removed by ``clean_stale_blocks`` (at the next start, and by its sidecar when
    it sees the daemon gone).
    """

    def __init__(self, name: str, size: int = 0, create: bool = False) -> None:
        if create and size <= 0:
            raise ValueError(f"size {size!r} must be > 0 for a new block")
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        fd = _posixshmem.shm_open("/" + name, flags, mode=0o600)
        try:
            if create:
                os.ftruncate(fd, size)
            else:
                size = os.fstat(fd).st_size
            self._mmap = mmap.mmap(fd, size) if size else None
        except BaseException:
            os.close(fd)
            if create:
                _posixshmem.shm_unlink("/" + name)
            raise
        os.close(fd)
        self.name = name
        self.size = size
        self.buf = memoryview(self._mmap) if self._mmap is not None else memoryview(b"")

    def close(self) -> None:
        """Unmap (the views made of ``buf`` must be released first). Safe to call twice."""
        if self.buf is not None:
            self.buf.release()
            self.buf = None
        if self._mmap is not None:
            self._mmap.close()
            self._mmap = None

    def unlink(self) -> None:
        """Remove the name from the system (the mappings stay valid until they are closed).
        FileNotFoundError if it is gone already."""
        _posixshmem.shm_unlink("/" + self.name)


#: every block this project creates is named PREFIX_<creator pid>_<12 hex digits>
BLOCK_PREFIXES = ("tdfh_ring", "tdfh_mbox")
_SHM_DIR = "/dev/shm"


_BLOCK_NAME = re.compile(rf"^(?:{'|'.join(BLOCK_PREFIXES)})_([0-9]{{1,10}})_[0-9a-f]{{12}}$")


def new_block_name(prefix: str) -> str:
    return f"{prefix}_{os.getpid()}_{os.urandom(6).hex()}"


def block_creator(name: str) -> int | None:
    """The pid of the process that created the block ``name``, from the name (``new_block_name``);
    None for a name that is not ours."""
    m = _BLOCK_NAME.match(name)
    return int(m.group(1)) if m else None


def clean_stale_blocks(shm_dir: str = _SHM_DIR) -> list[str]:
    """Remove the shared-memory blocks a killed daemon left behind (lifecycle side).

    A daemon unlinks its blocks when it closes them; one killed (SIGKILL) or crashed leaves them
    (its sidecar unlinks them, ``SharedBlock.unlink_orphan``, unless it died too), and the next
    start calls this. Only blocks that are ours are removed: named like
    ours (``BLOCK_PREFIXES``), regular files owned by this user, whose creator pid no longer exists.
    A block whose pid is alive (its daemon, or a recycled pid) is left alone. Returns the names
    removed.
    """
    removed = []
    try:
        names = os.listdir(shm_dir)
    except OSError:
        return removed
    uid = os.geteuid()
    for name in names:
        pid = block_creator(name)
        if pid is None:
            continue
        path = os.path.join(shm_dir, name)
        try:
            st = os.lstat(path)
        except OSError:
            continue
        if not stat.S_ISREG(st.st_mode) or st.st_uid != uid:
            continue
        try:
            os.kill(pid, 0)
            continue                    # the creator (or whoever has its pid) is alive
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue
        try:
            os.unlink(path)
            removed.append(name)
        except OSError:
            pass
    return removed


class RingError(Exception):
    """A shared-memory block is missing or is not what it claims to be."""


# --------------------------------------------------------------------------------------------------
# the ring
# --------------------------------------------------------------------------------------------------

class RecordBatch(list):
    """What ``RecordRing.pop_into`` returns: a list of the records as tuples in FIELD_NAMES order,
    which carries in ``raw`` the same records as the ring held them (n * RECORD_SIZE bytes, oldest
    first), for a consumer that stores the bytes (the MCAP logger writes them as they are). A slice
    or a copy of it is a plain list, without ``raw``. Consumer side."""

    __slots__ = ("raw",)


_OFF_WRITE = 0
_OFF_READ = 64
_OFF_DROPPED = 128
_OFF_INFO = 192
_HEADER_SIZE = 256
_MAGIC = b"TDFHREC1"
_INFO = struct.Struct("<8sQQQ")  # magic, record size, capacity, layout checksum

#: default capacity: a power of two holding at least 4 s at 1 kHz (8192 slots = 8.2 s, 2 MiB)
DEFAULT_CAPACITY = 8192


class SharedBlock:
    """Lifecycle of a shared-memory block owned by the process that created it (not real-time): the
    base of ``RecordRing`` and ``tdfh_rt.ipc.mailbox.Mailbox``."""

    _kind = "block"
    _owner: bool
    _shm: ShmBlock

    @classmethod
    def attach(cls, name: str):
        """Attach to an existing block by name (lifecycle side)."""
        try:
            shm = ShmBlock(name)
        except FileNotFoundError:
            raise RingError(f"no {cls._kind} named '{name}'") from None
        try:
            return cls(shm, owner=False)
        except Exception:
            shm.close()
            raise

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:  # pragma: no cover - each block has its own
        raise NotImplementedError

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def unlink(self) -> None:
        """Remove the block from the system (creator only, lifecycle side)."""
        if not self._owner:
            raise RingError(f"{self._kind} '{self.name}': only the process that created it unlinks it")
        self._unlink_name()

    def unlink_orphan(self, creator: int) -> None:
        """Remove the block although this process did not create it, when the dead process
        ``creator`` did: for the sidecar once its daemon is dead, which can no longer do it
        (lifecycle side). A block another process created is left alone."""
        if block_creator(self.name) == creator:
            self._unlink_name()

    def _unlink_name(self) -> None:
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        if self._owner:
            self.unlink()


class RecordRing(SharedBlock):
    """Single-producer single-consumer ring of tick records in shared memory.

    The loop process creates it (``RecordRing.create``) and pushes; the sidecar attaches by name
    (``RecordRing.attach``) and pops. ``push`` never blocks: a full ring counts the record as
    dropped. ``pop_into`` returns decoded tuples in FIELD_NAMES order (``FIELD_INDEX`` maps a name
    to its position) in a ``RecordBatch``, which also carries their bytes; ``pop_bytes`` returns the
    raw slots only.
    """

    _kind = "record ring"

    def __init__(self, shm: ShmBlock, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        buf = shm.buf
        if len(buf) < _HEADER_SIZE:
            raise RingError(f"shared memory '{shm.name}' is too small to be a record ring")
        magic, rsize, cap, crc = _INFO.unpack_from(buf, _OFF_INFO)
        if magic != _MAGIC:
            raise RingError(f"shared memory '{shm.name}' is not a record ring")
        if rsize != RECORD_SIZE or crc != LAYOUT_CRC:
            raise RingError(f"record ring '{shm.name}' has another record layout "
                            f"(size {rsize}, checksum {crc:#x}; this build: {RECORD_SIZE}, {LAYOUT_CRC:#x})")
        if cap < 1 or cap & (cap - 1) or len(buf) < _HEADER_SIZE + cap * RECORD_SIZE:
            raise RingError(f"record ring '{shm.name}' has a bad capacity {cap}")
        self.capacity = cap
        self._mask = cap - 1
        self._buf = buf
        self._w_mv = buf[_OFF_WRITE:_OFF_WRITE + 8].cast("Q")
        self._r_mv = buf[_OFF_READ:_OFF_READ + 8].cast("Q")
        self._d_mv = buf[_OFF_DROPPED:_OFF_DROPPED + 8].cast("Q")
        # producer-side and consumer-side cached copies of the counters each side owns
        self._w = self._w_mv[0]
        self._dropped = self._d_mv[0]
        self._r = self._r_mv[0]
        self._pack_into = RECORD_STRUCT.pack_into
        self._get = operator.attrgetter(*FIELD_NAMES)
        #: records refused by struct (a value out of range for its field); also counted as dropped
        self.pack_errors = 0
        self._closed = False

    # ---------------------------------------------------------------- lifecycle side

    @classmethod
    def create(cls, capacity: int = DEFAULT_CAPACITY, name: str | None = None) -> "RecordRing":
        """Create a new ring (lifecycle side). ``capacity`` must be a power of two."""
        if not isinstance(capacity, int) or capacity < 2 or capacity & (capacity - 1):
            raise ValueError(f"capacity {capacity!r} is not a power of two >= 2")
        size = _HEADER_SIZE + capacity * RECORD_SIZE
        shm = ShmBlock(name or new_block_name("tdfh_ring"), size, create=True)
        shm.buf[:_HEADER_SIZE] = bytes(_HEADER_SIZE)
        _INFO.pack_into(shm.buf, _OFF_INFO, _MAGIC, RECORD_SIZE, capacity, LAYOUT_CRC)
        return cls(shm, owner=True)

    def close(self) -> None:
        """Unmap (lifecycle side). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for mv in (self._w_mv, self._r_mv, self._d_mv):
            mv.release()
        self._buf = None
        self._shm.close()


    def addresses(self) -> tuple[int, int]:
        """The addresses of the first slot and of the shared write count, for a compiled producer
        (lockstep's C tick, ``tdfh_rt.sim.burst``), which publishes as ``push`` does and then hands
        its count back in ``_w``. Valid while the ring is open; no view of the block is kept, so
        ``close`` can unmap it. Lifecycle side."""
        import ctypes   # lazy: only lockstep's compiled tick asks; the loop's process never else
        view = ctypes.c_ubyte.from_buffer(self._buf, _HEADER_SIZE)
        slots = ctypes.addressof(view)
        del view
        view = ctypes.c_uint64.from_buffer(self._buf, _OFF_WRITE)
        wcount = ctypes.addressof(view)
        del view
        return slots, wcount

    def slot_offset(self, n: int) -> int:
        """The offset in the block of the slot of record number ``n`` (since creation)."""
        return _HEADER_SIZE + (n & self._mask) * RECORD_SIZE

    # ---------------------------------------------------------------- producer (real-time side)

    def push(self, rec: TickRecord) -> bool:
        """Copy ``rec`` into the next slot and publish it. Real-time side.

        One ``pack_into`` into shared memory and two counter stores: no I/O, no lock, no wait for the
        consumer. Returns False when the ring is full (or a field is out of range for its struct
        code); the record is then counted in ``dropped`` instead.
        """
        w = self._w
        if w - self._r_mv[0] >= self.capacity:
            self._dropped += 1
            self._d_mv[0] = self._dropped
            return False
        try:
            self._pack_into(self._buf, _HEADER_SIZE + (w & self._mask) * RECORD_SIZE, *self._get(rec))
        except struct.error:
            self.pack_errors += 1
            self._dropped += 1
            self._d_mv[0] = self._dropped
            return False
        w += 1
        self._w = w
        self._w_mv[0] = w  # publish after the slot is written
        return True

    # ---------------------------------------------------------------- consumer side

    def pending(self) -> int:
        """Records written and not yet popped (from the shared counters: valid on either side)."""
        n = self._w_mv[0] - self._r_mv[0]
        return n if n > 0 else 0

    def pop_bytes(self, max_n: int | None = None) -> bytes:
        """Copy out up to ``max_n`` records (default: all pending) as one bytes object of
        n * RECORD_SIZE bytes, oldest first, and release their slots."""
        r = self._r
        n = self._w_mv[0] - r
        if max_n is not None and n > max_n:
            n = max_n
        if n <= 0:
            return b""
        start = r & self._mask
        first = min(n, self.capacity - start)
        off = _HEADER_SIZE + start * RECORD_SIZE
        data = bytes(self._buf[off:off + first * RECORD_SIZE])
        if first < n:
            data += bytes(self._buf[_HEADER_SIZE:_HEADER_SIZE + (n - first) * RECORD_SIZE])
        r += n
        self._r = r
        self._r_mv[0] = r  # release the slots after they are copied
        return data

    def pop_into(self, max_n: int | None = None) -> RecordBatch:
        """Pop up to ``max_n`` records (default: all pending) as tuples in FIELD_NAMES order, in a
        ``RecordBatch`` whose ``raw`` holds their bytes (empty when nothing was pending)."""
        data = self.pop_bytes(max_n)
        batch = RecordBatch(RECORD_STRUCT.iter_unpack(data)) if data else RecordBatch()
        batch.raw = data
        return batch

    @property
    def written(self) -> int:
        """Records published by the producer since creation."""
        return self._w_mv[0]

    @property
    def read(self) -> int:
        """Records popped by the consumer since creation."""
        return self._r_mv[0]

    @property
    def dropped(self) -> int:
        """Records the producer could not publish (ring full or unpackable)."""
        return self._d_mv[0]
