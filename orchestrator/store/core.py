"""``Store``: the content-addressed store, composed of its parts (objects and trees, records, gc,
checkpoints) over one backend, and where it may be used (node-local or shared)."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any, Mapping

from orchestrator.hashing import hash_bytes
from orchestrator.store.backends import FsspecIO, LocalIO
from orchestrator.store.checkpoints import CheckpointsMixin
from orchestrator.store.errors import StoreNotShared
from orchestrator.store.gc import GcMixin
from orchestrator.store.records import RecordsMixin
from orchestrator.store.trees import ObjectsMixin

# file systems mounted over the network (or cluster file systems): a store there is not node-local
_NETWORK_FS = {
    "nfs", "nfs4", "cifs", "smb3", "smbfs", "lustre", "gpfs", "beegfs", "ceph", "cephfs", "glusterfs",
    "afs", "panfs", "wekafs", "9p", "fuse.glusterfs", "fuse.sshfs", "fuse.juicefs", "fuse.s3fs",
    "fuse.gcsfuse", "fuse.rclone", "fuse.cephfs", "fuse.ceph-fuse", "fuse.lustre", "fuse.weka",
}
_NODE_LOCAL_PROTOCOLS = {"memory", "file", "local"}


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


class Store(ObjectsMixin, RecordsMixin, CheckpointsMixin, GcMixin):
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
            self._io: LocalIO | FsspecIO = LocalIO(root)
            default_cache = os.path.join(root, "cache")
        else:
            import fsspec
            fs, root = fsspec.core.url_to_fs(url, **dict(storage_options or {}))
            self.url = url
            proto = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
            self.protocol = proto
            self._io = FsspecIO(fs, root)
            default_cache = os.path.join(
                os.environ.get("CITYWEB_CACHE") or os.path.expanduser("~/.cache/cityweb"),
                hash_bytes(url.encode())[:16])
        self.cache_dir = Path(cache_dir if cache_dir is not None else default_cache).absolute()
        for ns in ("objects", "actions", "runs", "refs", "checkpoints", "tmp", "quarantine"):
            self._io.makedirs(ns)
        self._host = socket.gethostname()

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    @property
    def backend(self) -> LocalIO | FsspecIO:
        """The file operations under the store root (``orchestrator.store.backends``): raw bytes,
        no digests checked; for the store's own record keeping (checkpoint pointers, claims)."""
        return self._io

    @property
    def host(self) -> str:
        """This machine's name, as records written through this store carry it."""
        return self._host

    # ---------------------------------------------------------------- placement
    def scratch_dir(self) -> Path | None:
        """A folder for a stage's work beside the store (its ``tmp/``) when the store is a local
        path, else None: on a shared file system, what a stage writes there every node sees."""
        return Path(self._io.root) / "tmp" if self.protocol == "local" else None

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
