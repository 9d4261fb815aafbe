"""File helpers: atomic writes (a temporary name in the same folder, then a rename), fsynced JSON-lines appends,
JSON-ready copies of values (:func:`to_plain`), input-file checks, folder locks and folder swaps."""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import fcntl
import hashlib
import json
import os
import socket
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterator

from .errors import InputError

__all__ = ["atomic_path", "write_json", "write_text", "append_jsonl", "to_plain", "check_file", "file_sha256",
           "folder_lock", "LOCK_NAME", "exchange_folders"]

#: The lock file ``eval`` and ``run`` hold in their output folder while they write into it.
LOCK_NAME = ".lock"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    ``suffix`` (default: ``path``'s own suffix) keeps writers that pick a format by extension happy.
    Nothing is left behind on failure, and an existing ``path`` is untouched until the rename.
    """
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():  # mkstemp makes 0600 files: give the result the usual umask mode
            os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, data: Any) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def append_jsonl(path: str | os.PathLike, row: dict) -> None:
    """Append ``row`` to ``path`` as one JSON line (the file is created when missing), flushed and fsynced before
    returning, so a row once written survives a kill or a power cut. The line is encoded before the file is
    opened: a row that cannot be encoded leaves the file untouched. The write holds an exclusive ``flock`` on the
    file, so processes appending to one file (two lanes sharing a row cache) never interleave their lines, and a
    reader that takes the lock (``nonrigid.evaluation.read_results``) never sees a line half written."""
    data = (json.dumps(row) + "\n").encode("utf-8")
    with open(path, "ab") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        view = memoryview(data)
        while view:
            view = view[os.write(fh.fileno(), view):]
        os.fsync(fh.fileno())


def to_plain(value: Any) -> Any:
    """A JSON-ready copy of ``value`` built from dicts, lists, str, int, float, bool and None.

    - dict: str keys, converted values; list and tuple: list; a dataclass instance: the dict of its fields.
    - torch tensor: nested lists of Python numbers (detached, on the CPU; a 0-d tensor gives a number);
      numpy array: ``tolist()``; numpy scalar: its Python value.
    - os.PathLike: its path string.
    - None, bool, int, float and str are kept, NaN and ±inf included (``json`` writes them as NaN / Infinity).
    - anything else: ``str(value)``.

    The result is also what ``torch.load(weights_only=True)`` accepts. torch and numpy are not imported here:
    a value can only be a tensor or an array if its library is loaded already.
    """
    np = sys.modules.get("numpy")
    if np is not None and isinstance(value, np.generic):  # before float: np.float64 is a float subclass
        return to_plain(value.item())
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if np is not None and isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return str(value)


def check_file(path: str | os.PathLike) -> Path:
    """``path`` as a Path, after checking that it names a non-empty file; InputError (file not found, is a
    folder, file is empty) otherwise."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found")
    if path.is_dir():
        raise InputError(path, "is a folder, expected a file")
    if path.stat().st_size == 0:
        raise InputError(path, "file is empty")
    return path


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in ``chunk``-byte blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, command: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``folder`` (its ``.lock`` file) for the block; never waits.

    A second holder gets :class:`~nonrigid.errors.InputError` naming the folder and the process
    that holds it. The kernel drops the lock when the holder exits, killed or not, so a stale
    ``.lock`` file never blocks a rerun.
    """
    folder = Path(folder)
    lock_path = folder / LOCK_NAME
    fh = open(lock_path, "a+", encoding="utf-8")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        fh.seek(0)
        holder = fh.read().strip() or "another process"
        fh.close()
        if exc.errno not in (errno.EAGAIN, errno.EACCES):
            raise
        raise InputError(folder, f"another {command} is writing into this folder ({holder}); wait for it to "
                                 "finish or pass another --out") from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(f"{command}, pid {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        yield lock_path
    finally:
        fh.close()


_RENAME_EXCHANGE = 2  # linux/fs.h


def exchange_folders(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Swap two folders in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported.

    Readers of either path see the old tree or the new one, never a mix and never nothing.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    result = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if result == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP if hasattr(errno, "ENOTSUP") else errno.EINVAL):
        return False  # an old kernel or a file system without the flag
    raise OSError(err, os.strerror(err), str(a))
