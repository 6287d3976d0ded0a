"""Action records (a stage's cache key -> its output tree) and run records (a run's nodes, its
state, names in ``refs/``, and the live metrics of its running nodes)."""

from __future__ import annotations

import json
import logging
import os
import re
from typing import Any, Mapping

from orchestrator.hashing import canonical_json, hash_bytes, is_digest
from orchestrator.store.backends import json_bytes, timestamp
from orchestrator.store.errors import MissingObject, StoreError

log = logging.getLogger(__name__)

RUN_STATES = ("running", "succeeded", "failed", "cancelled")
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_RUN_ID_RE = re.compile(r"(.+)-\d{8}-\d{6}-\d+")  # what ``run`` names a run: <config>-<time>-<pid>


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


class RecordsMixin:
    """``Store``'s action and run records (needs ``_io``, ``_host``, ``url`` and ``ObjectsMixin``)."""

    # ---------------------------------------------------------------- actions
    @staticmethod
    def _act(key: str) -> str:
        return f"actions/{key[:2]}/{key}.json"

    def put_action(self, key: str, outputs: str, *, metrics: Mapping[str, Any] | None = None,
                   wall_s: float | None = None, ray_task_id: str | None = None,
                   usage: Mapping[str, Any] | None = None) -> dict:
        """Record that stage ``key`` produced tree ``outputs``; written last, after its objects.
        ``usage``: what computing it took (peak memory, ``orchestrator.usage``), kept for cache hits.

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
            "host": self._host, "ray_task_id": ray_task_id, "created": timestamp(),
        }
        if usage:
            record["usage"] = dict(usage)
        record["checksum"] = _record_checksum(record)
        self._io.write_atomic(self._act(key), json_bytes(record))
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

    def drop_action(self, key: str) -> None:
        """Remove the action record of ``key`` (its stage then reruns); its objects stay until gc
        or ``discard``."""
        self._check(key)
        self._io.remove(self._act(key))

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
        now = timestamp()
        rec = {"format": "cityweb.run/1", "run_id": run_id, "state": "running", "meta": dict(meta or {}),
               "nodes": {}, "created": now, "updated": now, "finished": None,
               "host": self._host, "pid": os.getpid()}
        self._io.write_atomic(rel, json_bytes(rec))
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
        rec["updated"] = timestamp()
        self._io.write_atomic(f"runs/{run_id}.json", json_bytes(rec))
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
        rec["updated"] = rec["finished"] = timestamp()
        self._io.write_atomic(f"runs/{run_id}.json", json_bytes(rec))
        self.drop_live(run_id)  # the driver kept each node's final values in the record
        return rec

    def put_live(self, run_id: str, node: str, values: Mapping[str, Any]) -> None:
        """The newest metrics of a running node (written by its task, many times; read by the
        driver). Live records hold no digests: they never keep anything alive."""
        self._io.write_atomic(_live_rel(self._name(run_id, "run id"), node),
                              json_bytes({"node": node, "values": dict(values), "at": timestamp()}))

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
                self._io.write_atomic(f"runs/{rec['run_id']}.json", json_bytes(rec))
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
        self._io.write_atomic(rel, json_bytes({"name": name, "run_id": run_id, "created": timestamp()}))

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
