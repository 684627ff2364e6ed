"""Files written safely: replaced atomically (a crash or a full disk never leaves one half
written), and output paths checked before any work starts. Lifecycle side only: it does I/O and is
never called from the 1 kHz loop."""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
from pathlib import Path

from tdfh_rt.errors import UsageError


def cache_dir() -> Path:
    """The per-user cache folder of the built simulation kernels, the FFC designs and the validated
    configs of past runs; only a speed-up, never needed. ``$XDG_CACHE_HOME/tdfh-rt/`` when that is
    set, else the folder systemd made for our unit (``$CACHE_DIRECTORY``, its
    ``CacheDirectory=tdfh-rt``: an absolute path named ``tdfh-rt``, the first of its list; another
    service's, inherited by a tdfh-rt it started, is not ours), else ``~/.cache/tdfh-rt/``."""
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        own = os.environ.get("CACHE_DIRECTORY", "").split(":")[0]
        if os.path.isabs(own) and os.path.basename(own.rstrip("/")) == "tdfh-rt":
            return Path(own)
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tdfh-rt"


def code_stamp(files, packages=()) -> str:
    """What a cache entry was made by: a SHA-256 of the bytes of ``files`` and of the installed
    ``packages``' package files' paths, sizes and times (found without importing them). Raises
    OSError for a file that cannot be read."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
    for name in packages:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.origin:
            st = os.stat(spec.origin)
            h.update(f"{spec.origin} {st.st_size} {st.st_mtime_ns}".encode())
    return h.hexdigest()


def json_digest(stamp: str, data) -> str:
    """The check of a cache entry's JSON ``data`` under ``stamp``: a damaged digit fails it."""
    return hashlib.sha256((stamp + json.dumps(data, sort_keys=True)).encode()).hexdigest()


def _temp_beside(p: Path, mode: int | None) -> tuple[int, Path, int | None]:
    """Create the temporary file beside ``p``; returns (fd, its path, the mode to set). The mode is
    ``mode`` if given, else that of the file being replaced, else the default (0666 less the
    umask, as for any new file)."""
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    if mode is None:
        try:
            mode = p.stat().st_mode & 0o7777
        except OSError:
            mode = None
    try:
        os.unlink(tmp)            # a stale one of a crashed writer with this pid
    except FileNotFoundError:
        pass
    # O_EXCL | O_NOFOLLOW: never through a file or symlink someone else put at the temporary name
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666 if mode is None else mode)
    if mode is not None:
        try:
            os.fchmod(fd, mode)
        except BaseException:
            os.close(fd)
            os.unlink(tmp)
            raise
    return fd, tmp, mode


@contextlib.contextmanager
def _replacing(path, mode: int | None):
    """Yields (fd, path) of the temporary file; renames it over ``path`` when the block ends
    without an error, else removes it."""
    p = Path(path)
    fd, tmp, _ = _temp_beside(p, mode)
    try:
        yield fd, tmp
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_atomic(path, text: str, *, mode: int | None = None) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, flushed to disk, then
    renamed over it. The permissions are ``mode`` if given, else those of the file being replaced,
    else the default (0666 less the umask). On any error the temporary file is removed and the old
    file is left as it was."""
    with _replacing(path, mode) as (fd, _):
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


def backup_name(path) -> Path:
    """The first free backup name of ``path``: ``PATH.bak``, then ``PATH.bak.1``, ``PATH.bak.2``..."""
    p = Path(path)
    cand = p.with_name(p.name + ".bak")
    k = 0
    while os.path.lexists(cand):
        k += 1
        cand = p.with_name(f"{p.name}.bak.{k}")
    return cand


def keep_previous(path) -> Path | None:
    """Before ``path`` is replaced: copy the file there, byte for byte and with its permissions, to
    its first free backup name (``backup_name``; an earlier backup is never overwritten), written
    atomically as ``write_atomic``. Returns the backup's path, or None when there is no file."""
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode & 0o7777
    except FileNotFoundError:
        return None
    bak = backup_name(p)
    with _replacing(bak, mode) as (fd, _):
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return bak


def write_output(path, text: str, *, mode: int | None = None) -> Path | None:
    """A command's output file: the file already at ``path``, if any, is kept first
    (``keep_previous``), then ``text`` is written as ``write_atomic`` writes it. Returns the
    backup's path, or None when there was no file. Lifecycle side."""
    bak = keep_previous(path)
    write_atomic(path, text, mode=mode)
    return bak


def backups_since(folder, before: set[str]) -> list[Path]:
    """The backups (``NAME.bak``, ``NAME.bak.N``) made in ``folder`` since its listing ``before``
    (``set(os.listdir(folder))`` taken before the writing). Lifecycle side."""
    return sorted(p for p in Path(folder).iterdir() if p.name not in before and
                  (p.name.endswith(".bak") or ".bak." in p.name))


def previous_note(backups) -> str:
    """`` (the previous file is X)`` for a message that names what was written; "" if none."""
    names = [str(b) for b in backups if b]
    if not names:
        return ""
    if len(names) == 1:
        return f" (the previous file is {names[0]})"
    return f" (the previous files are {', '.join(names)})"


@contextlib.contextmanager
def atomic_path(path, *, mode: int | None = None):
    """For writers that want a file name (matplotlib's ``savefig``): yields a temporary path beside
    ``path``, created with the permissions of ``write_atomic``; when the block ends without an
    error it is flushed to disk and renamed over ``path``, else removed."""
    with _replacing(path, mode) as (fd, tmp):
        os.close(fd)
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())


def writable_dir(path: str, flag: str) -> Path:
    """``path`` as a folder that exists (created if missing) and can be written; else a
    ``UsageError`` naming ``flag``. Lifecycle side."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"'{path}' exists and is not a folder", where=flag)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create folder '{path}': {e.strerror}", where=flag) from None
    if not os.access(p, os.W_OK):
        raise UsageError(f"folder '{path}' is not writable", where=flag)
    return p


def writable_file(path: str, flag: str) -> Path:
    """``path`` as a file that can be created or replaced in an existing, writable folder; else a
    ``UsageError`` naming ``flag``. Lifecycle side."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"'{path}' is a folder, not a file", where=flag)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"'{parent}' is not a folder" if parent.exists() else
                         f"folder '{parent}' does not exist", where=flag)
    if not os.access(parent, os.W_OK):
        raise UsageError(f"folder '{parent}' is not writable", where=flag)
    return p
