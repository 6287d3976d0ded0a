"""Tagged, canonical hashing: the identities of blobs, trees and stage cache keys.

Ideas after redun's hashing scheme (not its code):

* **Every pre-image is tagged.** A digest is ``sha256(tag + b"\\0" + payload)`` with ``tag`` one of
  ``blob`` (raw bytes: files, tree manifests) or ``struct`` (canonical JSON of a Python value).
  Tags contain no NUL byte, so two pre-images with different tags always differ and a blob digest
  can never equal a struct digest: a file that happens to contain the JSON of a stage key cannot
  alias that key. Inside the ``struct`` domain the first list element names the record type
  (``["Stage", ...]``), as in redun's ``["Task", ...]`` / ``["CallNode", ...]``.
* **Canonical serialization.** A struct is hashed through one spelling only: JSON with sorted keys,
  no whitespace, UTF-8, no NaN/inf, floats in ``repr`` form (shortest round-trip), tuples written as
  lists, dataclasses as their field dicts, numpy scalars as Python scalars. Anything else (paths,
  sets, arrays, arbitrary objects) is refused with a ``TypeError`` naming where it was found:
  silently stringifying it would make keys depend on ``repr`` details.
* **Only semantics enter a key.** ``stage_key`` takes the stage name, its version, the recipe and
  the input digests. Resources, retries, placement and local paths are not parameters, so they
  cannot leak in; the caller passes the recipe dataclass (whose fields are by contract semantic).

Digests are 64 lowercase hex characters (sha256); ``is_digest`` checks the spelling.

The canonical form is frozen by literal digests in tests/test_hashing.py: changing it invalidates
every cache entry in every store, so it must be a deliberate, versioned decision.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from typing import Any, Mapping

__all__ = [
    "TAG_BLOB", "TAG_STRUCT", "blob_hasher", "hash_bytes", "canonical_json", "hash_struct",
    "stage_key", "is_digest",
]

TAG_BLOB = "blob"
TAG_STRUCT = "struct"

_DIGEST_RE = re.compile(r"[0-9a-f]{64}")


def _tagged(tag: str) -> "hashlib._Hash":
    if "\0" in tag or not tag:
        raise ValueError(f"bad hash tag {tag!r}")
    h = hashlib.sha256()
    h.update(tag.encode("ascii") + b"\0")
    return h


def blob_hasher() -> "hashlib._Hash":
    """A sha256 object already fed with the blob tag: feed it the bytes, read ``hexdigest()``.

    For streaming writers that hash while they copy (the store hashes each chunk as it writes it).
    """
    return _tagged(TAG_BLOB)


def hash_bytes(data: bytes) -> str:
    """Digest of a blob (file content, tree manifest): ``sha256(b"blob\\0" + data)``."""
    h = blob_hasher()
    h.update(data)
    return h.hexdigest()


def _normalize(obj: Any, where: str) -> Any:
    # bool before int: bool is an int subclass but must stay true/false
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)  # int subclasses (IntEnum) collapse to their value
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{where or 'value'}: {obj!r} cannot be hashed (NaN/inf have no canonical form)")
        return float(obj)
    if isinstance(obj, (list, tuple)):
        return [_normalize(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                # 1 and "1" would both become the JSON key "1": refuse rather than collide
                raise TypeError(f"{where or 'value'}: mapping key {k!r} is not a string")
            out[k] = _normalize(v, f"{where}.{k}" if where else k)
        return out
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _normalize(getattr(obj, f.name), f"{where}.{f.name}" if where else f.name)
                for f in dataclasses.fields(obj)}
    np = _numpy()
    if np is not None and isinstance(obj, np.generic) and not isinstance(obj, (np.void, np.datetime64,
                                                                              np.timedelta64)):
        return _normalize(obj.item(), where)
    raise TypeError(f"{where or 'value'}: cannot hash a {type(obj).__name__} ({obj!r:.60}); "
                    "use JSON types, tuples or dataclasses")


def _numpy():
    import sys
    return sys.modules.get("numpy")  # only if already imported: a numpy scalar implies it is


def canonical_json(obj: Any) -> bytes:
    """The one byte spelling of ``obj`` that ``hash_struct`` hashes (UTF-8 JSON, sorted keys)."""
    return json.dumps(_normalize(obj, ""), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=False, allow_nan=False).encode("utf-8")


def hash_struct(obj: Any) -> str:
    """Digest of a structured value: ``sha256(b"struct\\0" + canonical_json(obj))``.

    Equal values hash equal regardless of dict order or tuple-vs-list; ``1`` and ``1.0`` differ
    (they are different JSON), which is why recipes coerce their float fields to float.
    """
    h = _tagged(TAG_STRUCT)
    h.update(canonical_json(obj))
    return h.hexdigest()


def is_digest(s: Any) -> bool:
    """True for a 64-character lowercase hex sha256 digest."""
    return isinstance(s, str) and _DIGEST_RE.fullmatch(s) is not None


def stage_key(stage: str, version: int, recipe: Any, inputs: Mapping[str, str]) -> str:
    """The cache key of one stage instance (docs/design.md §2.4).

    ``hash_struct(["Stage", stage, version, recipe, [[name, digest], ...] sorted by name])``.
    Input names are kept beside their digests because swapping two inputs (scene <-> partition)
    changes the result. Pass only the recipe: resources, retries and paths must not be in it.
    """
    if not isinstance(stage, str) or not stage:
        raise ValueError(f"stage name must be a non-empty string, got {stage!r}")
    if isinstance(version, bool) or not isinstance(version, int):
        raise TypeError(f"stage {stage}: version must be an int, got {version!r}")
    pairs = []
    for name, digest in inputs.items():
        if not isinstance(name, str):
            raise TypeError(f"stage {stage}: input name {name!r} is not a string")
        if not is_digest(digest):
            raise ValueError(f"stage {stage}: input {name!r} is not a digest: {digest!r}")
        pairs.append([name, digest])
    pairs.sort()
    return hash_struct(["Stage", stage, version, recipe, pairs])
