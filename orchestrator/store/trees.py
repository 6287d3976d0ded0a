"""Objects and trees: blobs named by their digest, folders as tree manifests, and the cache of
materialized (read-only, verified) folders."""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import stat
import time
import uuid
from pathlib import Path
from typing import Any, BinaryIO, Callable, Mapping

from orchestrator.hashing import blob_hasher, canonical_json, hash_bytes, is_digest
from orchestrator.store.backends import CHUNK, rmtree
from orchestrator.store.errors import CorruptObject, MissingObject, StoreError

log = logging.getLogger(__name__)

TREE_FORMAT = 1
TREE_PREFIX = b'{"cityweb.tree":'  # how a manifest blob starts: gc tells trees from files by it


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


def walk_tree(folder: str | os.PathLike, put: Callable[[BinaryIO], tuple[str, int]]) -> Tree:
    """The tree of a folder, each regular file's bytes given to ``put`` (which returns their digest
    and size: ``Store`` stores them, ``hash_tree`` only hashes them).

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
                digest, size = put(f)
            rel = f"{rel_dir}/{name}" if rel_dir else name
            files[rel] = TreeEntry(digest, size, bool(st.st_mode & stat.S_IXUSR))
    return Tree(files, tuple(dirs))


def _hash_stream(stream: BinaryIO) -> tuple[str, int]:
    h, n = blob_hasher(), 0
    while chunk := stream.read(CHUNK):
        h.update(chunk)
        n += len(chunk)
    return h.hexdigest(), n


def hash_tree(folder: str | os.PathLike) -> str:
    """The digest ``Store.put_tree(folder)`` returns, computed without a store: nothing is written
    (how a user's dataset is keyed before it is checked and stored)."""
    return hash_bytes(walk_tree(folder, _hash_stream).manifest())


# (cache folder, digest) pairs this process has content-checked: a cached tree is rehashed on its
# first use in each process, then trusted (the cache is read-only, but not tamper-proof).
_CHECKED_CACHE: set[tuple[str, str]] = set()


def cache_problem(tree: Tree, folder: Path) -> str | None:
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


class ObjectsMixin:
    """``Store``'s objects, trees and cache (needs ``_io``, ``url`` and ``cache_dir``)."""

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
        return self.put_bytes(walk_tree(folder, self._put_stream).manifest())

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
                problem = cache_problem(self.open_tree(digest), final)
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
                    rmtree(build)  # another process won the race with an identical copy
            except BaseException:
                rmtree(build)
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
                rmtree(dest)
            else:
                for p in list(dest.iterdir()):
                    rmtree(p) if p.is_dir() else p.unlink()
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
        rmtree(aside)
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

