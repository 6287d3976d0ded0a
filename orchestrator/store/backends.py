"""Where the store's bytes live: a local path (``LocalIO``) or any fsspec URL (``FsspecIO``).

Both backends offer the same operations on paths relative to the store root: ``abs``, ``makedirs``,
``size`` and ``mtime`` (None when absent), ``touch``, ``open_read``, ``read_bytes``, the temp-file
protocol (``new_temp``, ``finish_temp``, ``abort_temp``, ``install``: existing wins),
``write_atomic``, ``remove``, ``remove_tree``, ``move``, ``listdir`` and ``walk_files`` (sorted).
They know nothing of digests or records; the store's other modules build on them.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, BinaryIO, Iterator

CHUNK = 1 << 20  # bytes per read while streaming and hashing


class LocalIO:
    """os-level I/O on a local (or mounted shared) path: fsync + atomic link/rename."""

    local = True

    def __init__(self, root: str):
        self.root = root

    def abs(self, rel: str) -> str:
        return os.path.join(self.root, rel)

    def makedirs(self, rel: str) -> None:
        path = self.abs(rel)
        if not os.path.isdir(path):
            os.makedirs(path, exist_ok=True)
            _fsync_dir(os.path.dirname(path))  # a new shard dir must survive a crash too

    def size(self, rel: str) -> int | None:
        try:
            return os.stat(self.abs(rel)).st_size
        except FileNotFoundError:
            return None

    def mtime(self, rel: str) -> float | None:
        try:
            return os.stat(self.abs(rel)).st_mtime
        except FileNotFoundError:
            return None

    def touch(self, rel: str) -> None:
        try:
            os.utime(self.abs(rel))
        except OSError:
            pass  # read-only mount, someone else's file: gc then keeps it for one grace period less

    def open_read(self, rel: str) -> BinaryIO:
        return open(self.abs(rel), "rb")

    def read_bytes(self, rel: str) -> bytes:
        with open(self.abs(rel), "rb") as f:
            return f.read()

    def new_temp(self) -> tuple[str, BinaryIO]:
        rel = f"tmp/{uuid.uuid4().hex}.{os.getpid()}.part"
        return rel, open(self.abs(rel), "xb")

    def finish_temp(self, f: BinaryIO) -> None:
        f.flush()
        os.fsync(f.fileno())
        f.close()

    def abort_temp(self, rel: str, f: BinaryIO | None) -> None:
        if f is not None:
            f.close()
        self.remove(rel)

    def install(self, tmp: str, final: str) -> bool:
        """Move a finished temp file to ``final`` unless it exists; True if this call installed it."""
        self.makedirs(os.path.dirname(final))
        src, dst = self.abs(tmp), self.abs(final)
        os.chmod(src, 0o444)
        try:
            os.link(src, dst)  # atomic, and fails instead of replacing: existing wins
        except FileExistsError:
            os.unlink(src)
            return False
        except OSError as e:
            if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
                raise
            if os.path.exists(dst):  # file system without hard links: check, then rename
                os.unlink(src)
                return False
            os.replace(src, dst)
            _fsync_dir(os.path.dirname(dst))
            return True
        os.unlink(src)
        _fsync_dir(os.path.dirname(dst))
        return True

    def write_atomic(self, rel: str, data: bytes) -> None:
        self.makedirs(os.path.dirname(rel))
        tmp, f = self.new_temp()
        try:
            f.write(data)
            self.finish_temp(f)
            f = None
            os.replace(self.abs(tmp), self.abs(rel))
        except BaseException:
            self.abort_temp(tmp, f)
            raise
        _fsync_dir(os.path.dirname(self.abs(rel)))

    def remove(self, rel: str) -> None:
        try:
            os.unlink(self.abs(rel))
        except FileNotFoundError:
            pass

    def remove_tree(self, rel: str) -> None:
        rmtree(self.abs(rel))

    def move(self, src: str, dst: str) -> None:
        self.makedirs(os.path.dirname(dst))
        os.replace(self.abs(src), self.abs(dst))

    def listdir(self, rel: str) -> list[str]:
        try:
            return sorted(os.listdir(self.abs(rel)))
        except FileNotFoundError:
            return []

    def walk_files(self, rel: str) -> Iterator[str]:
        base = self.abs(rel)
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames.sort()
            for name in sorted(filenames):
                yield os.path.relpath(os.path.join(dirpath, name), self.root).replace(os.sep, "/")


class FsspecIO:
    """The same operations through an fsspec filesystem (caveats: ``orchestrator.store``)."""

    local = False

    def __init__(self, fs: Any, root: str):
        self.fs = fs
        self.root = root.rstrip("/")

    def abs(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def makedirs(self, rel: str) -> None:
        self.fs.makedirs(self.abs(rel), exist_ok=True)

    def size(self, rel: str) -> int | None:
        try:
            info = self.fs.info(self.abs(rel))
        except FileNotFoundError:
            return None
        return None if info.get("type") == "directory" else int(info["size"])

    def mtime(self, rel: str) -> float | None:
        path = self.abs(rel)
        try:
            return self.fs.modified(path).timestamp()
        except FileNotFoundError:
            return None
        except (NotImplementedError, AttributeError, TypeError, ValueError):
            pass  # this filesystem has no modified(): read the time from info() below
        try:
            info = self.fs.info(path)
        except FileNotFoundError:
            return None
        for k in ("mtime", "LastModified", "last_modified", "updated", "created"):
            v = info.get(k)
            if isinstance(v, (int, float)):
                return float(v)
            if hasattr(v, "timestamp"):
                return v.timestamp()
        return None  # unknown age: gc treats it as young and keeps it

    def touch(self, rel: str) -> None:
        pass  # object stores cannot refresh an mtime without rewriting the object

    def open_read(self, rel: str) -> BinaryIO:
        return self.fs.open(self.abs(rel), "rb")

    def read_bytes(self, rel: str) -> bytes:
        return self.fs.cat_file(self.abs(rel))

    def new_temp(self) -> tuple[str, BinaryIO]:
        rel = f"tmp/{uuid.uuid4().hex}.{os.getpid()}.part"
        return rel, self.fs.open(self.abs(rel), "wb")

    def finish_temp(self, f: BinaryIO) -> None:
        f.close()  # closing completes the upload

    def abort_temp(self, rel: str, f: BinaryIO | None) -> None:
        if f is not None:
            try:
                f.close()
            except Exception:  # a half-written upload may refuse to close cleanly
                pass
        self.remove(rel)

    def install(self, tmp: str, final: str) -> bool:
        if self.size(final) is not None:
            self.remove(tmp)
            return False
        self.makedirs(final.rsplit("/", 1)[0])
        self.fs.mv(self.abs(tmp), self.abs(final))
        return True

    def write_atomic(self, rel: str, data: bytes) -> None:
        tmp, f = self.new_temp()
        try:
            f.write(data)
            self.finish_temp(f)
            f = None
            self.makedirs(rel.rsplit("/", 1)[0])
            self.fs.mv(self.abs(tmp), self.abs(rel))
        except BaseException:
            self.abort_temp(tmp, f)
            raise

    def remove(self, rel: str) -> None:
        try:
            self.fs.rm(self.abs(rel))
        except FileNotFoundError:
            pass

    def remove_tree(self, rel: str) -> None:
        try:
            self.fs.rm(self.abs(rel), recursive=True)
        except FileNotFoundError:
            pass

    def move(self, src: str, dst: str) -> None:
        self.makedirs(dst.rsplit("/", 1)[0])
        self.fs.mv(self.abs(src), self.abs(dst))

    def _rel(self, path: str) -> str:
        path = self.fs._strip_protocol(path)
        root = self.fs._strip_protocol(self.root)
        return path[len(root):].lstrip("/")

    def listdir(self, rel: str) -> list[str]:
        try:
            return sorted(self._rel(p).rsplit("/", 1)[-1] for p in self.fs.ls(self.abs(rel), detail=False))
        except FileNotFoundError:
            return []

    def walk_files(self, rel: str) -> Iterator[str]:
        try:
            paths = self.fs.find(self.abs(rel))
        except FileNotFoundError:
            return iter(())
        return iter(sorted(self._rel(p) for p in paths))


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on directories
    finally:
        os.close(fd)


def rmtree(path: str | Path) -> None:
    """rmtree that first restores write permission (materialized trees are read-only)."""
    path = str(path)
    if not os.path.lexists(path):
        return
    for dirpath, dirnames, _ in os.walk(path):
        try:
            os.chmod(dirpath, 0o755)
        except OSError:
            pass
    shutil.rmtree(path, ignore_errors=True)


def timestamp() -> float:
    """Now, in epoch seconds: what records and gc's grace period count in."""
    return time.time()


def json_bytes(obj: Any) -> bytes:
    """How every record (action, run, name, checkpoint pointer) is written: sorted, indented JSON."""
    return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode("utf-8") + b"\n"
