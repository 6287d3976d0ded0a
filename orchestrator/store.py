"""The content-addressed artifact store (DESIGN.md section 6).

Layout under the store root (Bazel's remote cache split into blobs and action results)::

    objects/ab/abcd...     immutable blobs named by their digest (orchestrator.hashing.hash_bytes);
                           a directory artifact is a *tree manifest* blob (canonical JSON
                           {"cityweb.tree": 1, "dirs": [...], "files": {path: {digest, size, exec?}}})
    actions/ab/<key>.json  stage cache key -> {outputs: tree digest, metrics, wall_s, host,
                           ray_task_id, created}
    runs/<run_id>.json     run records: state, meta, every node with its state, key and outputs
    refs/<name>.json       names of runs ("paper", "last-good"): named runs are gc roots
    live/<run_id>/<node>   the newest metrics a running node's task published (step, loss, PSNR),
                           written by the task, read by the driver; gone when the run ends
    checkpoints/<key>/     eEEEEEE_step_NNNNNNNNNNNN.json pointers to checkpoint trees of a running
                           stage, written by attempt epoch E; claim_EEEEEE_<token>.json: the
                           attempts that claimed the key (the newest one fences the others)
    tmp/                   partial writes; only ever renamed into place, stale ones swept by gc
    quarantine/            objects and records that failed verification, kept for inspection
    cache/                 (local backend) materialized read-only trees, disposable

Guarantees and why:

* **No torn objects.** A blob is streamed into ``tmp/`` while it is hashed, fsynced and then
  linked into ``objects/`` (``os.link``: atomic and never replaces; an existing object wins, which
  makes puts idempotent and concurrent writers harmless). A crash leaves only ``tmp/`` files.
* **No dangling actions.** ``put_action`` checks every object of the output tree exists before it
  writes the action record (atomically, last). ``get_action`` re-checks existence and sizes, so
  an action whose objects were lost or quarantined reads as a miss and the stage reruns.
* **Reads verify.** ``get_bytes`` and ``materialize`` rehash what they read; a mismatch moves the
  object to ``quarantine/`` (so the next put writes a fresh copy instead of "existing wins" keeping
  the bad one) and raises ``CorruptObject`` naming the digest.
* **gc is conservative.** Everything reachable from the roots, and everything younger than the
  grace period (a writer may not have recorded it yet), is kept.

Backends: a plain path or ``file://`` URL uses os-level fsync + rename/link (the strong guarantees
above). Any other fsspec URL (``memory://``, ``s3://``, ``gs://``...) goes through fsspec's
filesystem API: temp file + ``mv``. That is weaker: there is no fsync, ``mv`` on object stores is a
copy + delete (the copy is a full-object PUT, which object stores make visible atomically, so a
reader still never sees a partial object), "existing object wins" is check-then-move rather than
an atomic link (two writers of the same digest write identical bytes, so the race is benign), and
mtimes cannot be refreshed (gc's grace period then counts from the first write).

Multi-node: ``check_shared(n_nodes)`` refuses a node-local store (a local path on a non-network
file system, or ``memory://``) when the cluster has more than one node; pass ``shared=True`` for a
local path that is in fact mounted on every node (e.g. ``Store("/shared/cityweb", shared=True)``).
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import logging
import os
import random
import re
import shutil
import socket
import stat
import time
import uuid
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Mapping

from orchestrator.hashing import blob_hasher, canonical_json, hash_bytes, is_digest

__all__ = [
    "Store", "StoreError", "CorruptObject", "MissingObject", "StoreNotShared", "Tree", "TreeEntry",
    "Roots", "GcReport", "VerifyReport", "StoreCheckpointer", "RUN_STATES", "is_plan_record",
    "run_config_name",
]

log = logging.getLogger(__name__)

CHUNK = 1 << 20
TREE_FORMAT = 1
_TREE_PREFIX = b'{"cityweb.tree":'
RUN_STATES = ("running", "succeeded", "failed", "cancelled")
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_RUN_ID_RE = re.compile(r"(.+)-\d{8}-\d{6}-\d+")  # what ``run`` names a run: <config>-<time>-<pid>
# file systems mounted over the network (or cluster file systems): a store there is not node-local
_NETWORK_FS = {
    "nfs", "nfs4", "cifs", "smb3", "smbfs", "lustre", "gpfs", "beegfs", "ceph", "cephfs", "glusterfs",
    "afs", "panfs", "wekafs", "9p", "fuse.glusterfs", "fuse.sshfs", "fuse.juicefs", "fuse.s3fs",
    "fuse.gcsfuse", "fuse.rclone", "fuse.cephfs", "fuse.ceph-fuse", "fuse.lustre", "fuse.weka",
}
_NODE_LOCAL_PROTOCOLS = {"memory", "file", "local"}


# ----------------------------------------------------------------------------------------- errors

class StoreError(Exception):
    """Something about the store itself (not the user's input) is wrong."""


class MissingObject(StoreError):
    """A digest that is not in ``objects/`` (never written, collected, or quarantined)."""

    def __init__(self, digest: str, what: str = "object"):
        self.digest = digest
        super().__init__(f"{what} {digest} is not in the store")


class CorruptObject(StoreError):
    """An object whose bytes no longer hash to its name; it has been moved to quarantine."""

    def __init__(self, digest: str, detail: str, quarantined: str | None):
        self.digest = digest
        self.quarantined = quarantined
        where = f"; moved to {quarantined}" if quarantined else ""
        super().__init__(f"object {digest} is corrupt ({detail}){where}")


class Fenced(StoreError):
    """A newer attempt of the same stage claimed its checkpoints: this attempt (an orphan of a lost
    node or a killed driver) must stop writing."""


class StoreNotShared(StoreError):
    """A node-local store was given to a multi-node cluster: other nodes could not see artifacts."""


# ------------------------------------------------------------------------------------------ trees

@dataclasses.dataclass(frozen=True)
class TreeEntry:
    """One file of a tree: its blob digest, its size (for cheap existence checks), its exec bit."""
    digest: str
    size: int
    exec: bool = False


@dataclasses.dataclass(frozen=True)
class Tree:
    """A directory artifact: files by relative POSIX path, plus directories that hold nothing.

    Its digest is the blob digest of ``manifest()``; only content, sizes and exec bits enter it
    (never mtimes, owners or the folder's own name), so equal folders have equal digests.
    """
    files: Mapping[str, TreeEntry]
    dirs: tuple[str, ...] = ()

    def manifest(self) -> bytes:
        files = {}
        for path, e in self.files.items():
            files[path] = {"digest": e.digest, "size": e.size, **({"exec": True} if e.exec else {})}
        return canonical_json({"cityweb.tree": TREE_FORMAT, "dirs": sorted(self.dirs), "files": files})

    @property
    def size(self) -> int:
        """Total bytes of the files (not deduplicated)."""
        return sum(e.size for e in self.files.values())

    @classmethod
    def parse(cls, data: bytes, digest: str = "?") -> "Tree":
        """Parse and validate a manifest; paths that could escape the folder are refused."""
        try:
            m = json.loads(data.decode("utf-8"))
            if not isinstance(m, dict) or m.get("cityweb.tree") != TREE_FORMAT:
                raise ValueError("no cityweb.tree marker")
            files = {}
            for path, e in m["files"].items():
                _check_relpath(path)
                if not is_digest(e["digest"]) or not isinstance(e["size"], int) or e["size"] < 0:
                    raise ValueError(f"bad entry for {path!r}")
                files[path] = TreeEntry(e["digest"], e["size"], bool(e.get("exec", False)))
            dirs = tuple(m["dirs"])
            for d in dirs:
                _check_relpath(d)
        except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as e:
            raise StoreError(f"object {digest} is not a tree manifest ({e})") from None
        return cls(files, dirs)


def _check_relpath(path: Any) -> None:
    if not isinstance(path, str) or not path or path.startswith("/") or "\0" in path or "\\" in path:
        raise ValueError(f"bad path {path!r}")
    if any(part in ("", ".", "..") for part in path.split("/")):
        raise ValueError(f"bad path {path!r}")


# ------------------------------------------------------------------------------------- gc, verify

@dataclasses.dataclass(frozen=True)
class Roots:
    """What gc keeps, besides anything younger than the grace period.

    Roots are run records (their nodes' ``key``, ``outputs`` and ``inputs``), plus explicit action
    keys and object digests. Runs still ``running`` are roots so that a live run's checkpoints and
    fresh outputs survive a concurrent gc, unless their driver is known to be gone
    (``Store.driver_gone``; ``Store.close_interrupted_runs`` closes such runs). The newest
    successful run of every config name is always a root, whatever else exists; ``plan`` records
    (``meta.plan``) are never counted among the last N (they reach only a graph's prefix).
    """
    keep_last: int = 5           # the newest N runs (by creation time), plan records not counted
    newest_succeeded: bool = True  # the newest succeeded run of each config name
    named: bool = True           # every run that has a name in refs/
    in_progress: bool = True     # runs whose state is "running"
    runs: tuple[str, ...] = ()   # further run ids
    keys: tuple[str, ...] = ()   # further action / checkpoint keys
    digests: tuple[str, ...] = ()  # further objects (a tree keeps its files)


@dataclasses.dataclass
class GcReport:
    root_runs: list[str]
    marked_objects: int = 0
    deleted_objects: int = 0
    deleted_bytes: int = 0
    deleted_actions: int = 0
    deleted_checkpoints: int = 0
    deleted_tmp: int = 0
    deleted_cache: int = 0
    deleted_live: int = 0        # live-metric folders of runs no longer running
    dry_run: bool = False


@dataclasses.dataclass
class VerifyReport:
    checked: int
    bytes: int
    bad: list[str]                       # digests (or stray names) moved to quarantine
    broken_actions: list[str] | None     # keys whose objects are gone (full verify only)

    @property
    def ok(self) -> bool:
        return not self.bad and not self.broken_actions


# -------------------------------------------------------------------------------------- backends

class _LocalIO:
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
        _rmtree(self.abs(rel))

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


class _FsspecIO:
    """The same operations through an fsspec filesystem (see the module docstring for caveats)."""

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
            pass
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


def _rmtree(path: str | Path) -> None:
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


def _mount_fstype(path: str) -> str | None:
    """The file system type of the mount holding ``path`` (longest mount point prefix), Linux only."""
    try:
        with open("/proc/mounts") as f:
            mounts = [line.split()[1:3] for line in f if len(line.split()) >= 3]
    except OSError:
        return None
    path = os.path.realpath(path)
    best, kind = "", None
    for mnt, fstype in mounts:
        mnt = mnt.replace("\\040", " ")
        if (path == mnt or path.startswith(mnt.rstrip("/") + "/")) and len(mnt) >= len(best):
            best, kind = mnt, fstype
    return kind


def _now() -> float:
    return time.time()


# (cache folder, digest) pairs this process has content-checked: a cached tree is rehashed on its
# first use in each process, then trusted (the cache is read-only, but not tamper-proof).
_CHECKED_CACHE: set[tuple[str, str]] = set()


def _cache_problem(tree: Tree, folder: Path) -> str | None:
    """What differs between a materialized folder and its tree (None: identical content)."""
    want = dict(tree.files)
    seen_dirs = set()
    for dirpath, dirnames, filenames in os.walk(folder):
        rel_dir = os.path.relpath(dirpath, folder).replace(os.sep, "/")
        if rel_dir != ".":
            seen_dirs.add(rel_dir)
        for name in filenames:
            rel = name if rel_dir == "." else f"{rel_dir}/{name}"
            path = os.path.join(dirpath, name)
            e = want.pop(rel, None)
            if e is None:
                return f"extra file {rel}"
            if os.path.islink(path) or os.path.getsize(path) != e.size:
                return f"{rel}: size or type changed"
            h = blob_hasher()
            with open(path, "rb") as f:
                while chunk := f.read(CHUNK):
                    h.update(chunk)
            if h.hexdigest() != e.digest:
                return f"{rel}: content changed"
    if want:
        return f"missing file {sorted(want)[0]}"
    missing = set(tree.dirs) - seen_dirs
    return f"missing folder {sorted(missing)[0]}" if missing else None


def _record_checksum(rec: Mapping[str, Any]) -> str:
    """Digest of an action record's fields (all but ``checksum``): a flipped byte that still parses
    as JSON (a metric, a size) is caught too."""
    return hash_bytes(canonical_json({k: v for k, v in rec.items() if k != "checksum"}))


def is_plan_record(rec: Mapping[str, Any]) -> bool:
    """Whether a run record was written by ``plan`` (it reaches only the graph's cheap prefix)."""
    meta = rec.get("meta") or {}
    return bool(meta.get("plan")) or str(rec.get("run_id", "")).startswith("plan-")


def run_config_name(rec: Mapping[str, Any]) -> str | None:
    """The config name a run record belongs to: ``meta.name``, else its id without the
    ``-YYYYmmdd-HHMMSS-pid`` tail that ``run`` gives it (None when neither says)."""
    meta = rec.get("meta") or {}
    if isinstance(meta.get("name"), str):
        return meta["name"]
    m = _RUN_ID_RE.fullmatch(str(rec.get("run_id", "")))
    return m.group(1) if m else None


def _live_rel(run_id: str, node: str) -> str:
    """A node's live record: node names (``train_block[L0_0_0]``) made file-name safe and unique."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", node)[:80]
    return f"live/{run_id}/{safe}-{hash_bytes(node.encode())[-12:]}.json"


def _json(obj: Any) -> bytes:
    return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode("utf-8") + b"\n"


# ----------------------------------------------------------------------------------------- store

class Store:
    """A content-addressed store at ``url`` (a local path by default; any fsspec URL).

    ``shared=True`` declares that a local path is mounted on every node of the cluster (for
    ``check_shared``). ``cache_dir`` is where ``materialize`` keeps read-only trees; it defaults to
    ``<root>/cache`` for a local store and ``$CITYWEB_CACHE`` or ``~/.cache/cityweb/<url hash>``
    otherwise. ``storage_options`` go to fsspec (credentials, endpoints).
    """

    def __init__(self, url: str | os.PathLike, *, shared: bool = False,
                 cache_dir: str | os.PathLike | None = None,
                 storage_options: Mapping[str, Any] | None = None):
        url = os.fspath(url)
        self.shared = bool(shared)
        if url.startswith("file://"):
            url = url[len("file://"):]
        if "://" not in url:
            root = os.path.abspath(os.path.expanduser(url))
            self.url = root
            self.protocol = "local"
            self._io: _LocalIO | _FsspecIO = _LocalIO(root)
            default_cache = os.path.join(root, "cache")
        else:
            import fsspec
            fs, root = fsspec.core.url_to_fs(url, **dict(storage_options or {}))
            self.url = url
            proto = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
            self.protocol = proto
            self._io = _FsspecIO(fs, root)
            default_cache = os.path.join(
                os.environ.get("CITYWEB_CACHE") or os.path.expanduser("~/.cache/cityweb"),
                hash_bytes(url.encode())[:16])
        self.cache_dir = Path(cache_dir if cache_dir is not None else default_cache).absolute()
        for ns in ("objects", "actions", "runs", "refs", "checkpoints", "tmp", "quarantine"):
            self._io.makedirs(ns)
        self._host = socket.gethostname()

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    # ---------------------------------------------------------------- placement
    def is_node_local(self) -> bool:
        """True when other nodes cannot see this store (local non-network path, memory://)."""
        if self.shared:
            return False
        if self.protocol == "local":
            return _mount_fstype(self._io.root) not in _NETWORK_FS
        return self.protocol in _NODE_LOCAL_PROTOCOLS

    def check_shared(self, n_nodes: int) -> None:
        """Refuse a node-local store on a cluster of more than one node, with the way out."""
        if n_nodes > 1 and self.is_node_local():
            raise StoreNotShared(
                f"store {self.url} is node-local but the cluster has {n_nodes} nodes: workers on "
                "other nodes could not read or write its artifacts; use object storage "
                "(s3://bucket/path, gs://...), a path on a shared file system, or "
                "Store(path, shared=True) if this path is mounted on every node")

    # ---------------------------------------------------------------- objects
    @staticmethod
    def _obj(digest: str) -> str:
        return f"objects/{digest[:2]}/{digest}"

    @staticmethod
    def _check(digest: str) -> None:
        if not is_digest(digest):
            raise ValueError(f"not a digest: {digest!r}")

    def has(self, digest: str) -> bool:
        """Whether the object exists (no verification)."""
        self._check(digest)
        return self._io.size(self._obj(digest)) is not None

    def put_stream(self, stream: BinaryIO) -> str:
        """Store everything ``stream.read()`` yields; return its digest. See ``put_file``."""
        return self._put_stream(stream)[0]

    def _put_stream(self, stream: BinaryIO) -> tuple[str, int]:
        tmp, f = self._io.new_temp()
        try:
            h, n = blob_hasher(), 0
            while True:
                chunk = stream.read(CHUNK)
                if not chunk:
                    break
                h.update(chunk)
                f.write(chunk)
                n += len(chunk)
            digest = h.hexdigest()
            final = self._obj(digest)
            existing = self._io.size(final)
            if existing == n:
                self._io.abort_temp(tmp, f)
                self._io.touch(final)  # a fresh reference: restart its gc grace period
                return digest, n
            if existing is not None:
                self._quarantine(final, f"size {existing}, expected {n}")
            self._io.finish_temp(f)
            f = None
            self._io.install(tmp, final)
            return digest, n
        except BaseException:
            self._io.abort_temp(tmp, f)
            raise

    def put_file(self, path: str | os.PathLike) -> str:
        """Store a file's bytes (streamed, never whole in memory); return the digest.

        Idempotent: an object already present is kept and its mtime refreshed.
        """
        with open(path, "rb") as f:
            return self._put_stream(f)[0]

    def put_bytes(self, data: bytes) -> str:
        """Store a small blob; return its digest (nothing is written when it is already there)."""
        digest = hash_bytes(data)
        if self._io.size(self._obj(digest)) == len(data):
            self._io.touch(self._obj(digest))
            return digest
        return self._put_stream(io.BytesIO(data))[0]

    def put_tree(self, folder: str | os.PathLike) -> str:
        """Store a folder as a tree (files deduplicated by content); return the manifest's digest.

        Symlinks and special files are refused: an artifact must be self-contained bytes.
        Empty directories are kept; modes other than the exec bit, mtimes and owners are not.
        """
        root = Path(folder)
        if not root.is_dir():
            raise NotADirectoryError(f"put_tree: {root} is not a directory")
        files: dict[str, TreeEntry] = {}
        dirs: list[str] = []
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            rel_dir = os.path.relpath(dirpath, root).replace(os.sep, "/")
            rel_dir = "" if rel_dir == "." else rel_dir
            for name in dirnames:
                if os.path.islink(os.path.join(dirpath, name)):
                    raise StoreError(f"put_tree: {os.path.join(dirpath, name)} is a symlink")
            if not dirnames and not filenames and rel_dir:
                dirs.append(rel_dir)
            for name in sorted(filenames):
                path = os.path.join(dirpath, name)
                st = os.lstat(path)
                if not stat.S_ISREG(st.st_mode):
                    raise StoreError(f"put_tree: {path} is not a regular file")
                with open(path, "rb") as f:
                    digest, size = self._put_stream(f)
                rel = f"{rel_dir}/{name}" if rel_dir else name
                files[rel] = TreeEntry(digest, size, bool(st.st_mode & stat.S_IXUSR))
        return self.put_bytes(Tree(files, tuple(dirs)).manifest())

    def get_bytes(self, digest: str) -> bytes:
        """A whole blob, verified; ``CorruptObject`` (after quarantining it) on a hash mismatch."""
        self._check(digest)
        rel = self._obj(digest)
        try:
            data = self._io.read_bytes(rel)
        except FileNotFoundError:
            raise MissingObject(digest) from None
        got = hash_bytes(data)
        if got != digest:
            raise CorruptObject(digest, f"content hashes to {got}", self._quarantine(rel, "hash"))
        return data

    def open_tree(self, digest: str) -> Tree:
        """The parsed, verified manifest of a tree."""
        return Tree.parse(self.get_bytes(digest), digest)

    def materialize(self, digest: str, dest: str | os.PathLike | None = None) -> Path:
        """A local folder holding tree ``digest``, every file verified on the way out.

        Without ``dest``: a shared read-only folder in the cache, built once (in a temp folder,
        then renamed: concurrent callers agree) and returned for free afterwards. With ``dest``
        (absent or empty): a private copy with read-only files the caller may delete.
        """
        self._check(digest)
        if dest is None:
            final = self.cache_dir / "trees" / digest
            if final.is_dir() and (str(final), digest) not in _CHECKED_CACHE:
                problem = _cache_problem(self.open_tree(digest), final)
                if problem:
                    self._drop_cache(final, problem)
            if final.is_dir():
                _CHECKED_CACHE.add((str(final), digest))
                try:
                    os.utime(final)  # in use: gc's grace period for cache folders restarts
                except OSError:
                    pass
                return final
            tree = self.open_tree(digest)
            # the temp folder sits beside its final name: renaming a read-only folder within one
            # parent needs no write permission on it
            build = final.parent / f".tmp-{uuid.uuid4().hex}"
            build.mkdir(parents=True)
            try:
                self._fill(tree, build)
                for dirpath, _, _ in sorted(os.walk(build), reverse=True):
                    os.chmod(dirpath, 0o555)
                try:
                    os.rename(build, final)
                except OSError:
                    if not final.is_dir():
                        raise
                    _rmtree(build)  # another process won the race with an identical copy
            except BaseException:
                _rmtree(build)
                raise
            _CHECKED_CACHE.add((str(final), digest))
            return final
        dest = Path(dest)
        if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
            raise FileExistsError(f"materialize: {dest} exists and is not an empty folder")
        tree = self.open_tree(digest)
        created = not dest.exists()
        dest.mkdir(parents=True, exist_ok=True)
        try:
            self._fill(tree, dest)
        except BaseException:
            if created:
                _rmtree(dest)
            else:
                for p in list(dest.iterdir()):
                    _rmtree(p) if p.is_dir() else p.unlink()
            raise
        return dest

    def _drop_cache(self, folder: Path, why: str) -> None:
        """Remove a cache folder that no longer matches its tree (it is rebuilt from the objects)."""
        log.warning("store %s: cache folder %s does not match its tree (%s): rebuilt", self.url,
                    folder, why)
        aside = folder.parent / f".bad-{uuid.uuid4().hex}"
        try:
            os.rename(folder, aside)
        except OSError:
            return  # another process moved it first
        _rmtree(aside)
        _CHECKED_CACHE.discard((str(folder), folder.name))

    def _fill(self, tree: Tree, folder: Path) -> None:
        for d in tree.dirs:
            (folder / d).mkdir(parents=True, exist_ok=True)
        for rel, e in sorted(tree.files.items()):
            path = folder / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            self._copy_verified(e.digest, path)
            os.chmod(path, 0o555 if e.exec else 0o444)

    def _copy_verified(self, digest: str, path: Path) -> None:
        rel = self._obj(digest)
        h = blob_hasher()
        try:
            src = self._io.open_read(rel)
        except FileNotFoundError:
            raise MissingObject(digest) from None
        with src, open(path, "xb") as out:
            while True:
                chunk = src.read(CHUNK)
                if not chunk:
                    break
                h.update(chunk)
                out.write(chunk)
        got = h.hexdigest()
        if got != digest:
            path.unlink()
            raise CorruptObject(digest, f"content hashes to {got}", self._quarantine(rel, "hash"))

    def _quarantine(self, rel: str, why: str) -> str | None:
        """Move a bad file out of its namespace (so it reads as missing); return where it went."""
        dst = f"quarantine/{rel.rsplit('/', 1)[-1]}.{time.time_ns()}"
        try:
            self._io.move(rel, dst)
        except FileNotFoundError:
            return None  # someone else quarantined it first
        log.warning("store %s: quarantined %s (%s) -> %s", self.url, rel, why, dst)
        return dst

    # ---------------------------------------------------------------- actions
    @staticmethod
    def _act(key: str) -> str:
        return f"actions/{key[:2]}/{key}.json"

    def put_action(self, key: str, outputs: str, *, metrics: Mapping[str, Any] | None = None,
                   wall_s: float | None = None, ray_task_id: str | None = None) -> dict:
        """Record that stage ``key`` produced tree ``outputs``; written last, after its objects.

        Raises ``MissingObject`` if the tree or any of its files is not in the store, so a record
        can never point at objects that are not there.
        """
        self._check(key)
        tree = self.open_tree(outputs)
        for e in tree.files.values():
            if self._io.size(self._obj(e.digest)) != e.size:
                raise MissingObject(e.digest, f"object of tree {outputs}")
        record = {
            "format": "cityweb.action/1", "key": key, "outputs": outputs,
            "outputs_size": len(tree.manifest()), "metrics": dict(metrics or {}), "wall_s": wall_s,
            "host": self._host, "ray_task_id": ray_task_id, "created": _now(),
        }
        record["checksum"] = _record_checksum(record)
        self._io.write_atomic(self._act(key), _json(record))
        return record

    def get_action(self, key: str) -> dict | None:
        """The action record of ``key``, or None when it is absent or anything it names is not
        intact (missing, wrong size, unreadable manifest): then the stage simply reruns.

        Cheap: reads the small manifest and stats each file; full hashing happens on materialize.
        """
        self._check(key)
        rel = self._act(key)
        try:
            rec = json.loads(self._io.read_bytes(rel))
            outputs = rec["outputs"]
            if not is_digest(outputs) or rec.get("key") != key:
                raise ValueError("bad fields")
            if "checksum" in rec and rec["checksum"] != _record_checksum(rec):
                raise ValueError("checksum")
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            self._quarantine(rel, "unreadable action record")
            return None
        size = self._io.size(self._obj(outputs))
        if size != rec.get("outputs_size", size):
            if size is not None:
                self._quarantine(self._obj(outputs), "size")
            return None
        try:
            tree = self.open_tree(outputs)
        except StoreError:
            return None
        for e in tree.files.values():
            size = self._io.size(self._obj(e.digest))
            if size != e.size:
                if size is not None:
                    self._quarantine(self._obj(e.digest), f"size {size}, expected {e.size}")
                return None
        self._io.touch(rel)  # in use again: restart its gc grace period
        return rec

    # ---------------------------------------------------------------- runs
    @staticmethod
    def _name(name: str, what: str) -> str:
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            raise ValueError(f"bad {what} {name!r}: use letters, digits, '.', '_', '-'")
        return name

    def begin_run(self, run_id: str, meta: Mapping[str, Any] | None = None) -> dict:
        """Create the record of a new run (state ``running``); refuses an existing id."""
        rel = f"runs/{self._name(run_id, 'run id')}.json"
        if self._io.size(rel) is not None:
            raise StoreError(f"run {run_id} already exists")
        now = _now()
        rec = {"format": "cityweb.run/1", "run_id": run_id, "state": "running", "meta": dict(meta or {}),
               "nodes": {}, "created": now, "updated": now, "finished": None,
               "host": self._host, "pid": os.getpid()}
        self._io.write_atomic(rel, _json(rec))
        return rec

    def get_run(self, run_id: str) -> dict:
        rel = f"runs/{self._name(run_id, 'run id')}.json"
        try:
            return json.loads(self._io.read_bytes(rel))
        except FileNotFoundError:
            raise StoreError(f"no run {run_id}") from None

    def update_run(self, run_id: str, nodes: Mapping[str, Mapping[str, Any]]) -> dict:
        """Merge node fields into the run record (one writer per run: the driver).

        Node fields are free-form (state, stage, wall_s, cached, ...) but ``key`` (action key),
        ``outputs`` (tree digest) and ``inputs`` ({name: digest}) are what gc keeps alive.
        """
        rec = self.get_run(run_id)
        for node_id, fields in nodes.items():
            for f in ("key", "outputs"):
                if fields.get(f) is not None:
                    self._check(fields[f])
            rec["nodes"].setdefault(str(node_id), {}).update(fields)
        rec["updated"] = _now()
        self._io.write_atomic(f"runs/{run_id}.json", _json(rec))
        return rec

    def delete_run(self, run_id: str) -> None:
        """Remove a run record (and its live metrics): what it referenced is then kept only by
        other roots or gc's grace period."""
        self._io.remove(f"runs/{self._name(run_id, 'run id')}.json")
        self.drop_live(run_id)

    def finish_run(self, run_id: str, state: str) -> dict:
        """Close a run as ``succeeded``, ``failed`` or ``cancelled`` (it stops pinning gc roots
        as "in progress"; it may still be a root as named or among the last N)."""
        if state not in RUN_STATES[1:]:
            raise ValueError(f"finish_run: state must be one of {RUN_STATES[1:]}, got {state!r}")
        rec = self.get_run(run_id)
        rec["state"] = state
        rec["updated"] = rec["finished"] = _now()
        self._io.write_atomic(f"runs/{run_id}.json", _json(rec))
        self.drop_live(run_id)  # the driver kept each node's final values in the record
        return rec

    def put_live(self, run_id: str, node: str, values: Mapping[str, Any]) -> None:
        """The newest metrics of a running node (written by its task, many times; read by the
        driver). Live records hold no digests: they never keep anything alive."""
        self._io.write_atomic(_live_rel(self._name(run_id, "run id"), node),
                              _json({"node": node, "values": dict(values), "at": _now()}))

    def live(self, run_id: str) -> dict[str, dict]:
        """{node: newest published values} of a run's running nodes."""
        out = {}
        folder = f"live/{self._name(run_id, 'run id')}"
        for fname in self._io.listdir(folder):
            try:
                rec = json.loads(self._io.read_bytes(f"{folder}/{fname}"))
                out[str(rec["node"])] = dict(rec["values"])
            except (FileNotFoundError, ValueError, KeyError, TypeError, UnicodeDecodeError):
                continue
        return out

    def drop_live(self, run_id: str) -> None:
        self._io.remove_tree(f"live/{self._name(run_id, 'run id')}")

    def driver_gone(self, rec: Mapping[str, Any]) -> bool:
        """Whether a ``running`` run's driver is known to be dead: the record was begun on this host
        by a process that no longer exists. Records from other hosts are never judged (unknown is
        alive: a run is only released on evidence)."""
        pid = rec.get("pid")
        if rec.get("state") != "running" or rec.get("host") != self._host or not isinstance(pid, int):
            return False
        if pid == os.getpid():
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:  # another user's live process
            return False
        return False

    def close_interrupted_runs(self) -> list[str]:
        """Close every ``running`` run whose driver is gone (``driver_gone``) as ``failed``, marked
        ``interrupted``: it stops pinning its checkpoints beyond gc's grace period, and ``status``
        stops calling it running. Its nodes' checkpoints stay, so a rerun of its config resumes."""
        closed = []
        for rec in self._runs(strict=False):
            if self.driver_gone(rec):
                rec = self.finish_run(rec["run_id"], "failed")
                rec["interrupted"] = True
                self._io.write_atomic(f"runs/{rec['run_id']}.json", _json(rec))
                closed.append(rec["run_id"])
        return closed

    def list_runs(self) -> list[dict]:
        """All run records, oldest first (unreadable ones are skipped with a warning)."""
        return self._runs(strict=False)

    def _runs(self, strict: bool) -> list[dict]:
        out = []
        for name in self._io.listdir("runs"):
            if not name.endswith(".json"):
                continue
            try:
                out.append(json.loads(self._io.read_bytes(f"runs/{name}")))
            except FileNotFoundError:
                continue
            except (ValueError, UnicodeDecodeError) as e:
                if strict:
                    raise StoreError(f"run record runs/{name} is unreadable ({e}); gc refuses to "
                                     "guess its roots: repair or remove it") from None
                log.warning("store %s: skipping unreadable runs/%s", self.url, name)
        return sorted(out, key=lambda r: (r.get("created", 0), r.get("run_id", "")))

    def name_run(self, name: str, run_id: str | None) -> None:
        """Point ``name`` at a run (a gc root while named); ``run_id=None`` removes the name."""
        rel = f"refs/{self._name(name, 'name')}.json"
        if run_id is None:
            self._io.remove(rel)
            return
        self.get_run(run_id)
        self._io.write_atomic(rel, _json({"name": name, "run_id": run_id, "created": _now()}))

    def names(self) -> dict[str, str]:
        """{name: run id} for every named run."""
        out = {}
        for fname in self._io.listdir("refs"):
            if fname.endswith(".json"):
                try:
                    out[fname[:-5]] = json.loads(self._io.read_bytes(f"refs/{fname}"))["run_id"]
                except (FileNotFoundError, ValueError, KeyError):
                    continue
        return out

    # ---------------------------------------------------------------- checkpoints
    def checkpointer(self, key: str, keep: int = 2, claim: bool = False) -> "StoreCheckpointer":
        """A ``workers.common.Checkpointer`` for the stage whose action key is ``key``; ``claim``:
        this is a new attempt, which fences every earlier one (``StoreCheckpointer``)."""
        return StoreCheckpointer(self, key, keep, claim)

    # ---------------------------------------------------------------- gc
    def gc(self, roots: Roots = Roots(), grace_s: float = 24 * 3600.0, dry_run: bool = False) -> GcReport:
        """Delete what no root reaches and is older than ``grace_s`` seconds.

        Mark: root runs -> their node keys and digests; actions of root keys and every action
        younger than the grace period -> their trees -> files; checkpoints of nodes of runs in
        progress (or of ``roots.keys``) and checkpoints saved within the grace period -> trees.
        Checkpoints of finished runs are not kept: their stages completed or will start over.
        Sweep, in an order that never exposes a dangling action: actions, checkpoints, objects,
        then stale temp files and cache folders. Do not run it with a grace period shorter than
        the longest write in progress (an unrecorded object is only protected by its age).
        """
        io_ = self._io
        now = _now()

        def old(rel: str) -> bool:
            m = io_.mtime(rel)
            return m is not None and now - m >= grace_s  # unknown age: keep

        runs = self._runs(strict=True)
        running = {r["run_id"] for r in runs if r.get("state") == "running" and not self.driver_gone(r)}
        root_runs = set(roots.runs)
        real = [r for r in runs if not is_plan_record(r)]
        if roots.keep_last > 0:
            root_runs.update(r["run_id"] for r in real[-roots.keep_last:])
        if roots.newest_succeeded:
            newest = {run_config_name(r): r["run_id"] for r in real if r.get("state") == "succeeded"}
            newest.pop(None, None)
            root_runs.update(newest.values())
        if roots.named:
            root_runs.update(self.names().values())
        if roots.in_progress:
            root_runs |= running
        live_keys = set(roots.keys)
        ckpt_keys = set(roots.keys)  # checkpoints only matter to stages that may still resume
        live_digests = set(roots.digests)
        for r in runs:
            if r.get("run_id") not in root_runs:
                continue
            resumable = roots.in_progress and r["run_id"] in running
            for node in r.get("nodes", {}).values():
                if is_digest(node.get("key")):
                    live_keys.add(node["key"])
                    if resumable:
                        ckpt_keys.add(node["key"])
                if is_digest(node.get("outputs")):
                    live_digests.add(node["outputs"])
                inputs = node.get("inputs") or {}
                for d in (inputs.values() if isinstance(inputs, dict) else inputs):
                    if is_digest(d):
                        live_digests.add(d)

        dead_actions = []
        for rel in io_.walk_files("actions"):
            key = rel.rsplit("/", 1)[-1].removesuffix(".json")
            if key in live_keys or not old(rel):
                try:
                    live_digests.add(json.loads(io_.read_bytes(rel))["outputs"])
                except (FileNotFoundError, ValueError, KeyError, TypeError):
                    pass
            else:
                dead_actions.append(rel)

        dead_ckpts = []
        for key in io_.listdir("checkpoints"):
            ptrs = [f"checkpoints/{key}/{p}" for p in io_.listdir(f"checkpoints/{key}")]
            if key in ckpt_keys or any(not old(p) for p in ptrs):
                for p in ptrs:
                    try:
                        live_digests.add(json.loads(io_.read_bytes(p))["tree"])
                    except (FileNotFoundError, ValueError, KeyError, TypeError):
                        pass
            else:
                dead_ckpts.append(f"checkpoints/{key}")

        marked: set[str] = set()
        for d in live_digests:
            if not is_digest(d) or d in marked:
                continue
            marked.add(d)
            rel = self._obj(d)
            try:
                with io_.open_read(rel) as f:
                    is_tree = f.read(len(_TREE_PREFIX)) == _TREE_PREFIX
                if is_tree:
                    marked.update(e.digest for e in Tree.parse(io_.read_bytes(rel), d).files.values())
            except (FileNotFoundError, StoreError):
                pass

        report = GcReport(root_runs=sorted(root_runs), marked_objects=len(marked), dry_run=dry_run)
        for rel in dead_actions:
            report.deleted_actions += 1
            if not dry_run:
                io_.remove(rel)
        for rel in dead_ckpts:
            report.deleted_checkpoints += 1
            if not dry_run:
                io_.remove_tree(rel)
        for rel in io_.walk_files("objects"):
            name = rel.rsplit("/", 1)[-1]
            if name in marked or not old(rel):
                continue
            report.deleted_objects += 1
            report.deleted_bytes += io_.size(rel) or 0
            if not dry_run:
                io_.remove(rel)
        for rel in io_.walk_files("tmp"):
            if old(rel):
                report.deleted_tmp += 1
                if not dry_run:
                    io_.remove(rel)
        for run_id in io_.listdir("live"):
            if run_id not in running:
                report.deleted_live += 1
                if not dry_run:
                    io_.remove_tree(f"live/{run_id}")
        trees = self.cache_dir / "trees"
        if trees.is_dir():
            for p in trees.iterdir():
                if p.name not in marked and now - p.lstat().st_mtime >= grace_s:
                    report.deleted_cache += 1
                    if not dry_run:
                        _rmtree(p)
        return report

    # ---------------------------------------------------------------- verify
    def verify(self, sample: int | None = None, seed: int | None = None) -> VerifyReport:
        """Rehash every object (or ``sample`` random ones); quarantine and report the bad ones.

        A full verify also lists actions that no longer hold (their objects were quarantined or
        lost); they need no repair: ``get_action`` reports them as misses and the stages rerun.
        """
        rels = list(self._io.walk_files("objects"))
        if sample is not None and sample < len(rels):
            rels = random.Random(seed).sample(rels, sample)
        bad, nbytes = [], 0
        for rel in rels:
            name = rel.rsplit("/", 1)[-1]
            if not is_digest(name) or rel != self._obj(name):
                self._quarantine(rel, "stray file")
                bad.append(name)
                continue
            h = blob_hasher()
            try:
                with self._io.open_read(rel) as f:
                    while chunk := f.read(CHUNK):
                        h.update(chunk)
                        nbytes += len(chunk)
            except FileNotFoundError:
                continue  # collected or quarantined meanwhile
            if h.hexdigest() != name:
                self._quarantine(rel, "hash")
                bad.append(name)
        broken = None
        if sample is None:
            broken = []
            for rel in self._io.walk_files("actions"):
                key = rel.rsplit("/", 1)[-1].removesuffix(".json")
                if is_digest(key) and self.get_action(key) is None:
                    broken.append(key)
            bad += self._verify_cache()
        return VerifyReport(checked=len(rels), bytes=nbytes, bad=bad, broken_actions=broken)

    def _verify_cache(self) -> list[str]:
        """Rehash every materialized tree in the cache; remove (and name) those that differ from
        their tree, or whose tree is gone: ``materialize`` rebuilds them from the objects."""
        bad = []
        trees = self.cache_dir / "trees"
        if not trees.is_dir():
            return bad
        for folder in sorted(trees.iterdir()):
            if folder.name.startswith(".") or not folder.is_dir():
                continue
            try:
                problem = _cache_problem(self.open_tree(folder.name), folder)
            except (StoreError, ValueError) as e:
                problem = f"its tree cannot be read ({e})"
            if problem:
                self._drop_cache(folder, problem)
                bad.append(f"cache/trees/{folder.name} ({problem})")
        return bad


# ----------------------------------------------------------------------------------- checkpointer

class StoreCheckpointer:
    """``workers.common.Checkpointer`` kept in the store under ``checkpoints/<key>/``.

    ``save`` stores the folder as a tree (unchanged files cost nothing: deduplicated) and then
    writes a small pointer record atomically, so a crash mid-save leaves the previous checkpoint
    intact. ``latest`` materializes the newest pointer's tree read-only and falls back to the
    one before if that tree turns out corrupt or missing: that is why two are kept.

    Fencing: a task attempt opens its checkpointer with ``claim=True``, which takes the next epoch
    (one above every epoch seen in the folder) and writes a claim. Pointers carry their writer's
    epoch. An attempt whose claim is no longer the newest (a worker orphaned by a lost node or a
    killed driver, still running beside its retry) gets ``Fenced`` from ``save`` and ``check``
    instead of overwriting or pruning the retry's checkpoints; ``latest`` and ``steps`` see only
    epochs up to the reader's own, so a retry resumes from the newest progress of any earlier
    attempt. Claims are ordered by (epoch, token): two attempts that race for one epoch still
    agree on which one is newer.
    """

    _POINTER = re.compile(r"(?:e(\d+)_)?step_(\d+)\.json")
    _CLAIM = re.compile(r"claim_(\d+)_([0-9a-f]+)\.json")

    def __init__(self, store: Store, key: str, keep: int = 2, claim: bool = False):
        if not is_digest(key):
            raise ValueError(f"checkpointer key must be an action key (digest), got {key!r}")
        if keep < 1:
            raise ValueError("keep must be >= 1")
        self.store, self.key, self.keep = store, key, keep
        self._dir = f"checkpoints/{key}"
        pointers, claims = self._scan()
        self.epoch = max([p[0] for p in pointers] + [c[0] for c in claims], default=0)
        self.token = ""
        if claim:
            self.epoch += 1
            self.token = uuid.uuid4().hex
            rec = {"format": "cityweb.claim/1", "key": key, "epoch": self.epoch, "host": store._host,
                   "pid": os.getpid(), "created": _now()}
            store._io.write_atomic(f"{self._dir}/claim_{self.epoch:06d}_{self.token}.json", _json(rec))

    def _scan(self) -> tuple[list[tuple[int, int, str]], list[tuple[int, str]]]:
        """(epoch, step, file name) of every pointer (files without an epoch: 0) and (epoch, token)
        of every claim in the folder."""
        pointers, claims = [], []
        for name in self.store._io.listdir(self._dir):
            if m := self._POINTER.fullmatch(name):
                pointers.append((int(m.group(1) or 0), int(m.group(2)), name))
            elif m := self._CLAIM.fullmatch(name):
                claims.append((int(m.group(1)), m.group(2)))
        return pointers, claims

    @staticmethod
    def _name(epoch: int, step: int) -> str:
        return f"e{epoch:06d}_step_{step:012d}.json"

    def _visible(self) -> list[tuple[int, int, str]]:
        """(step, epoch, file name) of the pointers this attempt may read, oldest first."""
        return sorted((st, e, name) for e, st, name in self._scan()[0] if e <= self.epoch)

    def check(self) -> None:
        """Raise ``Fenced`` when a newer attempt has claimed this key."""
        newest = max(self._scan()[1], default=None)
        if newest is not None and newest > (self.epoch, self.token):
            raise Fenced(f"checkpoints of {self.key}: attempt epoch {newest[0]} took over from epoch "
                         f"{self.epoch}; this attempt stops")

    def steps(self) -> list[int]:
        """Saved steps visible to this attempt, oldest first."""
        return sorted({st for st, _, _ in self._visible()})

    def save(self, step: int, folder: Path) -> None:
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise ValueError(f"checkpoint step must be a non-negative int, got {step!r}")
        self.check()
        tree = self.store.put_tree(folder)
        rec = {"format": "cityweb.checkpoint/1", "key": self.key, "step": step, "tree": tree,
               "epoch": self.epoch, "created": _now(), "host": self.store._host}
        self.store._io.write_atomic(f"{self._dir}/{self._name(self.epoch, step)}", _json(rec))
        self.check()  # taken over while saving: leave the pruning to the newer attempt
        for _, _, name in self._visible()[:-self.keep]:
            self.store._io.remove(f"{self._dir}/{name}")

    def latest(self) -> Path | None:
        for step, _, name in reversed(self._visible()):
            rel = f"{self._dir}/{name}"
            try:
                tree = json.loads(self.store._io.read_bytes(rel))["tree"]
                return self.store.materialize(tree)
            except FileNotFoundError:
                continue
            except (StoreError, ValueError, KeyError, TypeError) as e:
                log.warning("checkpoint %s step %d unusable (%s); trying the previous one",
                            self.key, step, e)
        return None
