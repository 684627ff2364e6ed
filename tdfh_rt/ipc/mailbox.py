"""The command mailbox in POSIX shared memory: one command slot written by the sidecar and read by the
loop once per tick (a seqlock; a command older than its sender's timeout expires unread), and one
acknowledgement slot written back by the loop. ``Mailbox.poll`` and ``Mailbox.ack`` are real-time
side; ``send`` (the sidecar's) and the lifecycle are not. The command codes are here; the refusal
reasons are ``tdfh_rt.states``. The memory layout: docs/ipc.md.
"""

from __future__ import annotations

import threading
import time
from tdfh_rt.ipc.ring import RingError, SharedBlock, ShmBlock, new_block_name
from tdfh_rt.states import REASON_NONE, REFUSAL_REASONS, REFUSED_EXPIRED, REFUSED_SHUTTING_DOWN, refusal_text


ARM = 1
DISARM = 2
STOP = 3
MODE = 4
SELECT = 5      # mode = scenario index, arg1 = disturbance case (only while DISARMED)
SET_GAIN = 6    # mode = gain index, arg1 = value (only while DISARMED)
COMMAND_NAMES = {ARM: "arm", DISARM: "disarm", STOP: "stop", MODE: "mode", SELECT: "select",
                 SET_GAIN: "set_gain"}

ACK_OK = 0
ACK_REFUSED = 1
#: ``send``'s reason when the loop did not take the command before it expired (it never acts on it)
NO_ANSWER = "no answer from the loop"
#: ``send``'s reason when the loop took the command but sent no ack within ``TAKEN_WAIT_S`` more: the
#: loop stalled (or died) in the tick that took it, so it may have acted on it
NO_ACK = "the loop took the command but did not answer: it may have acted on it"

_ACK_GRACE_NS = 50_000_000
#: how long ``send`` waits past the expiry for the ack of a command the loop has taken (a loop
#: stalled that long in one tick has failed: the bench MCU's watchdog, and under systemd the
#: service's, act on it first)
TAKEN_WAIT_S = 2.0
# word offsets are in docs/ipc.md; the code indexes uint64/float64 words (offset // 8)
_MB_MAGIC_OFF = 192
_MB_MAGIC = b"TDFHMBX1"
_MB_SIZE = 256


class Mailbox(SharedBlock):
    """One command slot from the sidecar (writer) to the loop (reader), and one ack slot back.

    Loop side, once per tick::

        code = mailbox.poll()          # 0: nothing new
        if code:
            ...mailbox.mode, mailbox.arg1, mailbox.arg2...
            mailbox.ack(ACK_OK)        # or mailbox.ack(ACK_REFUSED, REFUSED_...)

    Sidecar side: ``send(code, mode, arg1, arg2, timeout) -> (ok, reason)``.
    """

    _kind = "mailbox"

    def __init__(self, shm: ShmBlock, owner: bool) -> None:
        buf = shm.buf
        if len(buf) < _MB_SIZE or bytes(buf[_MB_MAGIC_OFF:_MB_MAGIC_OFF + 8]) != _MB_MAGIC:
            raise RingError(f"shared memory '{shm.name}' is not a mailbox")
        self._shm = shm
        self._owner = owner
        self._u = buf[:_MB_SIZE].cast("Q")   # uint64 view, index = offset // 8
        self._f = buf[:_MB_SIZE].cast("d")   # float64 view of the same bytes
        # loop: the last command seq taken (acked, or taken and not acked: never taken twice)
        self._seen = max(self._u[16], self._u[14])
        self._sent = self._seen              # sidecar: last command seq sent
        self.code = 0
        self.mode = 0
        self.arg1 = 0.0
        self.arg2 = 0.0
        self._send_lock = threading.Lock()
        self._closed = False

    # ---------------------------------------------------------------- lifecycle side

    @classmethod
    def create(cls, name: str | None = None) -> "Mailbox":
        """Create a new mailbox (lifecycle side, in the loop's process)."""
        shm = ShmBlock(name or new_block_name("tdfh_mbox"), _MB_SIZE, create=True)
        shm.buf[:_MB_SIZE] = bytes(_MB_SIZE)
        shm.buf[_MB_MAGIC_OFF:_MB_MAGIC_OFF + 8] = _MB_MAGIC
        return cls(shm, owner=True)

    def close(self) -> None:
        """Unmap (lifecycle side); waits for a ``send`` in flight in another thread to finish."""
        with self._send_lock:
            if self._closed:
                return
            self._closed = True
            self._u.release()
            self._f.release()
            self._shm.close()


    # ---------------------------------------------------------------- loop (real-time side)

    def poll(self) -> int:
        """The code of a new command, or 0. Real-time side.

        Reads one integer when there is nothing new. On a new command it copies ``mode``, ``arg1``
        and ``arg2`` into attributes and returns the code; the loop must then call ``ack``. A command
        caught while the sidecar is still writing it is left for the next tick. A command older than
        its sender's timeout (the sender has already reported "no answer") is refused here as
        expired and never reaches the loop, so a late loop cannot act on a command the operator
        was told had failed.
        """
        # uint64 words: [0] seq, [8] writing seq, [9] code, [10] mode, [13] expires, [14] taken seq
        u = self._u
        s = u[0]
        if s == self._seen:
            return 0
        code = u[9]
        self.mode = u[10]
        f = self._f            # float64 words: [11] arg1, [12] arg2
        self.arg1 = f[11]
        self.arg2 = f[12]
        expires = u[13]
        if u[8] != s:  # the writer started another command meanwhile: take it next tick
            return 0
        self._seen = s
        # taken, before the clock is read: a sender that finds it not taken at its deadline (past
        # the expiry) knows that this store, and so the reading below, comes later and refuses it
        u[14] = s
        if time.monotonic_ns() > expires:
            self.ack(ACK_REFUSED, REFUSED_EXPIRED)
            return 0
        self.code = code
        return code

    def ack(self, result: int = ACK_OK, reason: int = REASON_NONE, detail: int = 0,
            x1: float = 0.0, x2: float = 0.0) -> None:
        """Answer the command last returned by ``poll``. Real-time side: six word stores.

        ``result`` 0 (ACK_OK) accepts; nonzero refuses, with ``reason`` one of the REFUSED_* codes;
        ``detail`` and ``x1``, ``x2`` say more where the reason has them (REFUSED_NOT_READY: the
        failsafe check's code, ``states.FAILSAFE_CODE``, and the sample's theta and psi).
        """
        u = self._u            # [16] ack seq, [17] result, [18] reason, [19] detail; f[20], f[21]
        u[17] = result
        u[18] = reason
        u[19] = detail
        self._f[20] = x1
        self._f[21] = x2
        u[16] = self._seen  # publish after result, reason and detail

    # ---------------------------------------------------------------- sidecar side

    def send(self, code: int, mode: int = 0, arg1: float = 0.0, arg2: float = 0.0,
             timeout: float = 1.0) -> tuple[bool, str]:
        """Post a command and wait for the loop's ack (not real-time; thread-safe in the sender).

        Returns (True, "") when accepted, (False, reason) when refused, and (False, ``NO_ANSWER``)
        when the loop did not take the command within ``timeout`` seconds (plus 50 ms for an ack
        already on its way): the command expires then, and a loop that polls later refuses it
        without acting. A command the loop took in time is always answered with its own ack, which
        ``send`` waits up to ``TAKEN_WAIT_S`` more for (a tick that stalled after taking it); past
        that it returns (False, ``NO_ACK``). Waits in 1 ms sleeps.
        """
        ok, reason, _ = self.post(code, mode, arg1, arg2, timeout)
        return ok, reason

    def post(self, code: int, mode: int = 0, arg1: float = 0.0, arg2: float = 0.0,
             timeout: float = 1.0) -> tuple[bool, str, int]:
        """``send``, with the ack's detail word as well: (accepted, reason, detail). An accepted
        SET_GAIN's detail is the tick the new gain took effect on."""
        if code not in COMMAND_NAMES:
            raise ValueError(f"command code {code!r} (allowed: {sorted(COMMAND_NAMES)})")
        with self._send_lock:
            if self._closed:
                return False, REFUSAL_REASONS[REFUSED_SHUTTING_DOWN], 0
            u = self._u
            f = self._f
            s = max(self._sent, u[0]) + 1
            u[8] = s           # seqlock: mark the payload as being written
            u[9] = int(code)
            u[10] = int(mode)
            f[11] = float(arg1)
            f[12] = float(arg2)
            expires = time.monotonic_ns() + int(timeout * 1e9)
            u[13] = expires
            u[0] = s           # publish after the payload
            self._sent = s
            # a loop that took the command before it expired acks it in the same tick: wait a bit
            # past the expiry for an ack on its way, and for as long as TAKEN_WAIT_S once the loop
            # has marked it taken (a tick that stalled after taking it), so that a command the loop
            # acted on is never reported as "no answer"
            deadline = expires + _ACK_GRACE_NS
            taken_deadline = expires + int(TAKEN_WAIT_S * 1e9)
            while True:
                if u[16] == s:
                    result = u[17]
                    reason = u[18]
                    detail = u[19]
                    if result == ACK_OK:
                        return True, "", detail
                    return False, refusal_text(reason, detail, f[20], f[21]), detail
                now = time.monotonic_ns()
                if now >= deadline:
                    if u[14] != s:
                        return False, NO_ANSWER, 0
                    if now >= taken_deadline:
                        return False, NO_ACK, 0
                time.sleep(0.001)
