"""The content-addressed file store beside the database: every file the record refers to, by sha256.

Layout: ``ROOT/ab/cdef...`` (the first two hex digits as a folder); a file is written under
``ROOT/tmp/<pid>-<random>`` first, fsynced, then renamed to its name (and the folder fsynced), so
the store never holds a file whose bytes do not hash to its name, whatever kills the process.
Temporary files of processes that are gone are removed by :meth:`FileStore.sweep`. Folders are
created 0700 and files 0600: the record is the patient's, readable by its owner only.
"""
from __future__ import annotations

import errno
import hashlib
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from ankle_ocp.errors import BadInput, RecordingFailed

#: the one place the store's bytes reach the OS (tests put a full disk here)
os_write = os.write
HEX = re.compile(r"^[0-9a-f]{64}$")
CHUNK = 1 << 20


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class StoreCheck:
    files: int                  #: files in the store
    bad: tuple[str, ...]        #: names whose bytes do not hash to the name
    stale_tmp: int              #: temporary files of dead processes removed


class FileStore:
    """Files by sha256 under ``root`` (see the module docstring)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def path(self, sha: str) -> Path:
        if not HEX.match(sha):
            raise ValueError(f"not a sha256: {sha!r}")
        return self.root / sha[:2] / sha[2:]

    def has(self, sha: str) -> bool:
        return self.path(sha).is_file()

    def _mkdir(self, path: Path) -> None:
        try:
            path.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise BadInput(f"cannot create the record's file store here ({exc.strerror}: the folder is read-only "
                               "or not this user's)", file=str(path)) from None
            raise RecordingFailed(f"cannot create the record's file store {path} ({exc.strerror or exc}); "
                                  "nothing was recorded") from None

    def put(self, data: bytes, sha: str | None = None) -> str:
        """Store ``data`` (``sha``: its sha256, when known); return its sha256. A file already there is
        left as it is."""
        sha = sha or sha256_bytes(data)
        target = self.path(sha)
        if target.is_file():
            return sha
        tmpdir = self.root / "tmp"
        if not self.root.is_dir():
            self._mkdir(self.root)              # the store itself 0700, not only its leaves
        self._mkdir(tmpdir)
        self._mkdir(target.parent)
        tmp = tmpdir / f"{os.getpid()}-{os.urandom(6).hex()}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise BadInput(f"cannot write the record's file store ({exc.strerror}: the folder is read-only or "
                               "not this user's)", file=str(self.root)) from None
            raise RecordingFailed(f"cannot write the record's file store {self.root} ({exc.strerror or exc}); "
                                  "nothing was recorded; every earlier record is kept") from None
        try:
            try:
                view = memoryview(data)
                while view:
                    k = os_write(fd, view)
                    if k <= 0:
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                    view = view[k:]
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, target)
            _fsync_dir(target.parent)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise RecordingFailed(f"cannot write the record's file store {self.root} ({exc.strerror or exc}); "
                                  "nothing was recorded; every earlier record is kept") from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return sha

    def put_many(self, items: Iterable[tuple[str, bytes]]) -> None:
        """Store several files, (sha256, bytes) each, as :meth:`put` does, side by side: their writes
        and fsyncs overlap, so the file system commits them together (a visit's ten files in about
        the time of two or three); the first failure is raised once every file is whole or removed."""
        todo = {sha: data for sha, data in items if not self.path(sha).is_file()}
        if len(todo) <= 1:
            for sha, data in todo.items():
                self.put(data, sha)
            return
        with ThreadPoolExecutor(min(8, len(todo)), thread_name_prefix="store") as pool:
            for _ in pool.map(lambda item: self.put(item[1], item[0]), todo.items()):
                pass

    def put_file(self, path: str | os.PathLike) -> tuple[str, int]:
        """Store the bytes of the file ``path``; return (sha256, size)."""
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise BadInput(f"cannot read ({exc.strerror or exc.__class__.__name__})", file=str(path)) from None
        return self.put(data), len(data)

    def read(self, sha: str) -> bytes:
        return self.path(sha).read_bytes()

    def names(self) -> list[str]:
        """Every sha256 in the store."""
        if not self.root.is_dir():
            return []
        out = []
        for d in sorted(self.root.iterdir()):
            if d.is_dir() and len(d.name) == 2:
                out.extend(d.name + f.name for f in sorted(d.iterdir()) if HEX.match(d.name + f.name))
        return out

    def sweep(self) -> int:
        """Remove temporary files left by processes that are gone; return how many."""
        tmpdir = self.root / "tmp"
        n = 0
        if tmpdir.is_dir():
            for f in tmpdir.iterdir():
                pid = f.name.split("-", 1)[0]
                if not pid.isdigit() or not _alive(int(pid)):
                    f.unlink(missing_ok=True)
                    n += 1
        return n

    def check(self) -> StoreCheck:
        """Hash every file of the store against its name; sweep dead temporary files."""
        names = self.names()
        bad = tuple(s for s in names if sha256_file(self.path(s)) != s)
        return StoreCheck(len(names), bad, self.sweep())
