"""The MAVLink 2 signing key file and the signing timestamp (docs/telemetry.md): the key is the
SHA-256 of a passphrase, as MAVProxy's ``signing`` commands make it, kept in hex in a 0600 file
(``tdfh-rt keygen FILE`` writes it). Lifecycle side."""

from __future__ import annotations

import hashlib
import os
import stat
import time
from pathlib import Path

from tdfh_rt.fileio import write_atomic
from tdfh_rt.sidecar.process import SidecarError

#: MAVLink signing timestamps count 10 us from 2015-01-01 00:00 UTC
SIGNING_EPOCH = 1420070400
KEY_HEADER = "# tdfh-rt MAVLink 2 signing key: SHA-256 of a passphrase (MAVProxy: signing key PASSPHRASE)"
MIN_PASSPHRASE = 8


class KeyFileError(SidecarError):
    """A passphrase or a key file that cannot be used (the message names the file and the fix)."""


def passphrase_to_key(passphrase: str) -> bytes:
    """The 32-byte signing key of a passphrase: SHA-256 of its ASCII bytes (MAVProxy's rule)."""
    try:
        data = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise KeyFileError("keygen: the passphrase must be ASCII (MAVProxy encodes it as ASCII)") from None
    return hashlib.sha256(data).digest()


def key_id(key: bytes) -> str:
    """A short fingerprint to compare keys by, without showing them."""
    return hashlib.sha256(b"tdfh-rt key id" + key).hexdigest()[:12]


def write_key_file(path: str | Path, key: bytes, force: bool = False) -> Path:
    """Write the key in hex with mode 0600 (created that way, then renamed into place)."""
    p = Path(path)
    if p.is_dir():
        raise KeyFileError(f"keygen: '{p}' is a folder")
    if p.exists() and not force:
        raise KeyFileError(f"keygen: '{p}' exists (give --force to replace it)")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise KeyFileError(f"keygen: folder '{parent}' does not exist")
    try:
        write_atomic(p, f"{KEY_HEADER}\n{key.hex()}\n", mode=0o600)
    except OSError as e:
        raise KeyFileError(f"keygen: cannot write '{p}': {e.strerror or e}") from None
    return p


def load_key(path: str | Path) -> bytes | None:
    """The key in ``path``, or None when the file does not exist (the command channel stays off).

    Raises KeyFileError for a file that exists but cannot be used: unreadable, readable or
    writable by group or others, or not one line of 64 hex digits.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return None
    except OSError as e:
        raise KeyFileError(f"telemetry.key_file: cannot read '{p}': {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"telemetry.key_file: '{p}' is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"telemetry.key_file: '{p}' has permissions {mode:04o}; it must be "
                             f"readable by its owner only (chmod 600 {p})")
    try:
        text = p.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else "not ASCII text"
        raise KeyFileError(f"telemetry.key_file: cannot read '{p}': {why}") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) != 1 or len(lines[0]) != 64 or any(c not in "0123456789abcdefABCDEF" for c in lines[0]):
        raise KeyFileError(f"telemetry.key_file: '{p}' is not a key file (one line of 64 hex digits; "
                             "make one with: tdfh-rt keygen FILE)")
    return bytes.fromhex(lines[0])


def signing_timestamp(now: float | None = None) -> int:
    now = time.time() if now is None else now
    return int((max(now, SIGNING_EPOCH) - SIGNING_EPOCH) * 1e5)
