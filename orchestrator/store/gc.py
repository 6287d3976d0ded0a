"""Garbage collection (mark from the roots, sweep what is old and unreached), verification, and
``discard``: the targeted removal that undoes a run which failed on bad input."""

from __future__ import annotations

import dataclasses
import json
import random
from typing import Iterable

from orchestrator.hashing import blob_hasher, is_digest
from orchestrator.store.backends import CHUNK, rmtree, timestamp
from orchestrator.store.errors import StoreError
from orchestrator.store.records import is_plan_record, run_config_name
from orchestrator.store.trees import TREE_PREFIX, Tree, cache_problem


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


class GcMixin:
    """``Store``'s gc, verify and discard (needs the other mixins, ``_io`` and ``cache_dir``)."""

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
        now = timestamp()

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
                    is_tree = f.read(len(TREE_PREFIX)) == TREE_PREFIX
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
                        rmtree(p)
        return report

    def referenced(self) -> set[str]:
        """Every object that some run record, action or checkpoint reaches (trees with their
        files): gc's mark phase with every run a root and no grace period."""
        roots: set[str] = set()
        for rec in self.list_runs():
            for node in rec.get("nodes", {}).values():
                for d in [node.get("outputs"), *(node.get("inputs") or [])]:
                    if isinstance(d, str):
                        roots.add(d.split("/")[0])
        for rel in self._io.walk_files("actions"):
            try:
                roots.add(json.loads(self._io.read_bytes(rel))["outputs"])
            except (FileNotFoundError, ValueError, KeyError, TypeError):
                pass
        for key in self._io.listdir("checkpoints"):
            roots |= self.checkpoint_trees(key)
        live = set()
        for d in roots:
            live.add(d)
            try:
                live.update(e.digest for e in self.open_tree(d).files.values())
            except (StoreError, ValueError):
                pass
        return live

    def discard(self, trees: Iterable[str]) -> list[str]:
        """Delete these trees, their files and their cache folders, except what ``referenced``
        still reaches; return the digests deleted.

        For undoing a run at once (no grace period, unlike gc): an identical object that a
        concurrent writer has stored but not yet recorded goes too (its ``put_action`` then fails
        and that stage reruns).
        """
        candidates = set()
        for d in trees:
            candidates.add(d)
            try:
                candidates.update(e.digest for e in self.open_tree(d).files.values())
            except StoreError:
                pass
        gone = sorted(candidates - self.referenced())
        for d in gone:
            self._io.remove(self._obj(d))
            rmtree(self.cache_dir / "trees" / d)
        return gone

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
                problem = cache_problem(self.open_tree(folder.name), folder)
            except (StoreError, ValueError) as e:
                problem = f"its tree cannot be read ({e})"
            if problem:
                self._drop_cache(folder, problem)
                bad.append(f"cache/trees/{folder.name} ({problem})")
        return bad
