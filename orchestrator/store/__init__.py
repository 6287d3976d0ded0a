"""The content-addressed artifact store (docs/design.md §9).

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
local path that is in fact mounted on every node (e.g. ``Store("/mnt/cityweb", shared=True)``).

Modules: ``core`` (``Store`` and where it may be used), ``backends`` (local and fsspec I/O),
``trees`` (objects, tree manifests, the cache), ``records`` (actions, runs, names, live metrics),
``checkpoints`` and ``gc`` (gc, verify, ``referenced``/``discard``). ``Store`` is assembled from
one part per module; callers import the names below from ``orchestrator.store``.
"""

from orchestrator.store.backends import CHUNK
from orchestrator.store.checkpoints import StoreCheckpointer
from orchestrator.store.core import Store
from orchestrator.store.errors import CorruptObject, Fenced, MissingObject, StoreError, StoreNotShared
from orchestrator.store.gc import GcReport, Roots, VerifyReport
from orchestrator.store.records import RUN_STATES, is_plan_record, run_config_name
from orchestrator.store.trees import TREE_FORMAT, Tree, TreeEntry, hash_tree

__all__ = [
    "Store", "StoreError", "CorruptObject", "MissingObject", "StoreNotShared", "Fenced", "Tree",
    "TreeEntry", "Roots", "GcReport", "VerifyReport", "StoreCheckpointer", "RUN_STATES",
    "is_plan_record", "run_config_name", "hash_tree", "CHUNK", "TREE_FORMAT",
]
