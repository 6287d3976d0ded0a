"""Checkpoints of running stages: ``StoreCheckpointer`` (pointers to checkpoint trees, fenced by
attempt epochs) and the store's methods over a stage's checkpoint folder."""

from __future__ import annotations

import json
import logging
import os
import re
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

from orchestrator.hashing import hash_struct, is_digest
from orchestrator.store.backends import json_bytes, timestamp
from orchestrator.store.errors import Fenced, StoreError

if TYPE_CHECKING:
    from orchestrator.store.core import Store

log = logging.getLogger(__name__)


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

    def __init__(self, store: "Store", key: str, keep: int = 2, claim: bool = False):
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
            rec = {"format": "cityweb.claim/1", "key": key, "epoch": self.epoch, "host": store.host,
                   "pid": os.getpid(), "created": timestamp()}
            store.backend.write_atomic(f"{self._dir}/claim_{self.epoch:06d}_{self.token}.json",
                                       json_bytes(rec))

    def _scan(self) -> tuple[list[tuple[int, int, str]], list[tuple[int, str]]]:
        """(epoch, step, file name) of every pointer (files without an epoch: 0) and (epoch, token)
        of every claim in the folder."""
        pointers, claims = [], []
        for name in self.store.backend.listdir(self._dir):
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
               "epoch": self.epoch, "created": timestamp(), "host": self.store.host}
        self.store.backend.write_atomic(f"{self._dir}/{self._name(self.epoch, step)}", json_bytes(rec))
        self.check()  # taken over while saving: leave the pruning to the newer attempt
        for _, _, name in self._visible()[:-self.keep]:
            self.store.backend.remove(f"{self._dir}/{name}")

    def latest(self) -> Path | None:
        for step, _, name in reversed(self._visible()):
            found = self._open(step, name)
            if found is not None:
                return found
            log.warning("checkpoint %s step %d unusable; trying the previous one", self.key, step)
        return None

    def at(self, step: int) -> Path | None:
        """The checkpoint of ``step`` (the newest epoch's that is readable), or None."""
        for st, _, name in reversed(self._visible()):
            if st == step and (found := self._open(st, name)) is not None:
                return found
        return None

    def _open(self, step: int, name: str) -> Path | None:
        """The tree of pointer ``name`` materialized, or None if it is missing or corrupt."""
        try:
            tree = json.loads(self.store.backend.read_bytes(f"{self._dir}/{name}"))["tree"]
            return self.store.materialize(tree)
        except FileNotFoundError:
            return None
        except (StoreError, ValueError, KeyError, TypeError) as e:
            log.warning("checkpoint %s step %d: %s", self.key, step, e)
            return None

    def part(self, name: str) -> "StoreCheckpointer":
        """A claimed checkpointer of its own for one worker of a group (``workers.common``'s
        ``Checkpointer.part``): key ``hash_struct(["CheckpointPart", key, name])``, so each worker's
        retries fence its own earlier attempts, as the stage's do."""
        return StoreCheckpointer(self.store, hash_struct(["CheckpointPart", self.key, name]), self.keep, claim=True)


class CheckpointsMixin:
    """``Store``'s checkpoint folders, ``checkpoints/<key>/`` (needs ``_io``)."""

    def checkpointer(self, key: str, keep: int = 2, claim: bool = False) -> StoreCheckpointer:
        """A ``workers.common.Checkpointer`` for the stage whose action key is ``key``; ``claim``:
        this is a new attempt, which fences every earlier one (``StoreCheckpointer``)."""
        return StoreCheckpointer(self, key, keep, claim)

    def checkpoint_trees(self, key: str) -> set[str]:
        """The trees that the checkpoint pointers of ``key`` name (unreadable pointers skipped)."""
        trees = set()
        folder = f"checkpoints/{key}"
        for name in self._io.listdir(folder):
            try:
                trees.add(json.loads(self._io.read_bytes(f"{folder}/{name}"))["tree"])
            except (FileNotFoundError, ValueError, KeyError, TypeError):
                pass
        return trees

    def drop_checkpoints(self, key: str) -> set[str]:
        """Remove every checkpoint and claim of ``key``; return the trees they named (their objects
        stay until gc or ``discard``)."""
        trees = self.checkpoint_trees(key)
        self._io.remove_tree(f"checkpoints/{key}")
        return trees
