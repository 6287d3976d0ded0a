"""What every stage shares: typed recipes, the one-line input error, the checkpoint interface.

A stage is a pure function ``run(recipe, inputs, out, ckpt) -> metrics``: ``inputs`` maps names to
read-only artifact folders, ``out`` is an empty folder the stage fills, ``ckpt`` saves and restores
progress of long stages. The store (orchestrator/store/) implements the folders and the
checkpointer; standalone runs use plain folders (``FolderCheckpointer``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import reprlib
import shutil
import sys
import tempfile
import types
import typing
import zipfile
from pathlib import Path
from typing import Any, Protocol, TypeVar

import yaml

T = TypeVar("T")


class BadInput(Exception):
    """A user-facing error: one line naming the file, key or value and what was expected."""


class QualityError(Exception):
    """A stage's output fails one of its quality guards (a bake far worse than the field it baked):
    one line naming the block and the numbers. Never retried (the same inputs give the same
    output) and not bad input (nothing is rolled back: the inputs stay cached for a new recipe)."""


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlong = 3, 60, 60, 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr`` of a user's value for an error line, at most ``limit`` characters: a huge or deeply
    shared value (YAML aliases) must not make the error itself take minutes and gigabytes."""
    try:
        text = _REPR.repr(value)
    except Exception:  # a repr that raises (an int past the digit limit) still gets a name
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def num(v: Any, digits: int = 2) -> str:
    """A number for a console line (log.jsonl keeps it whole): ``num(18.993123036875023)`` ->
    ``"18.99"``, ``num(None)`` -> ``"n/a"``."""
    return "n/a" if v is None else f"{v:.{digits}f}"


def metrics_line(metrics: dict) -> str:
    """A stage's metrics dict as one readable console line, numbers rounded by what they are: dB
    (``*psnr*``, ``*_db``) to 2 decimals, SSIM and LPIPS to 3, seconds (``*_s``) to 0.1, other
    floats to 4 significant digits; nested values and lists are left out (log.jsonl has them).

    >>> metrics_line({"l0_psnr": 20.588370872678112, "l0_ssim": 0.71234, "wall_s": 12.345, "views": 6})
    'l0_psnr 20.59, l0_ssim 0.712, wall_s 12.3, views 6'"""
    out = []
    for k, v in metrics.items():
        if isinstance(v, bool) or not isinstance(v, (int, float, type(None))):
            continue
        if v is None:
            v = num(None)
        elif isinstance(v, float):
            digits = (2 if "psnr" in k or k.endswith("_db") else 3 if "ssim" in k or "lpips" in k
                      else 1 if k.endswith("_s") else None)
            v = f"{v:.{digits}f}" if digits is not None else f"{v:.4g}"
        out.append(f"{k} {v}")
    return ", ".join(out)


class _Refused(yaml.YAMLError):
    """YAML that parses but is refused: aliases, anchors, duplicate keys."""


class _StrictSafeLoader(yaml.SafeLoader):
    """SafeLoader without anchors, aliases or duplicate keys: an alias can multiply a 600-byte file
    into gigabytes (a "billion laughs"), and with a duplicate key the later block silently wins."""

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise _Refused(f"line {event.start_mark.line + 1}: YAML alias *{event.anchor} is not allowed "
                           "(anchors and aliases can hide or multiply values; write the value out)")
        if getattr(event, "anchor", None) is not None:
            raise _Refused(f"line {event.start_mark.line + 1}: YAML anchor &{event.anchor} is not allowed "
                           "(anchors and aliases can hide or multiply values; write the value out)")
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        lines: dict[Any, int] = {}
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode):
                key, line = self.construct_object(key_node), key_node.start_mark.line + 1
                if key in lines:
                    raise _Refused(f"duplicate key {short_repr(key)} at lines {lines[key]} and {line} "
                                   "(expected each key once: the later would silently win)")
                lines[key] = line
        return super().construct_mapping(node, deep)


def load_yaml(text: str, where: str, what: str = "file") -> Any:
    """Plain data from YAML ``text`` through the strict safe loader; ``where`` and ``what`` name
    it in the one-line ``BadInput`` for invalid or refused YAML."""
    loader = _StrictSafeLoader(text)
    try:
        return loader.get_single_data()
    except _Refused as e:
        raise BadInput(f"{where}: {e}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark else ""
        raise BadInput(f"{where}: {what} is not valid YAML{at} ({str(e).splitlines()[0]})") from None
    except ValueError as e:  # a scalar the constructor cannot build (an int of 5000 digits)
        raise BadInput(f"{where}: {what} is not valid YAML ({short_repr(str(e))})") from None
    except RecursionError:
        raise BadInput(f"{where}: {what} nests too deeply (expected a config's few levels)") from None
    finally:
        loader.dispose()


def read_yaml(path: str | os.PathLike, what: str = "file") -> Any:
    """A YAML file's data (see :func:`load_yaml`); unreadable or non-UTF-8 files are one-line
    ``BadInput`` naming ``path`` and ``what`` it is."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BadInput(f"{path}: cannot read {what} ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise BadInput(f"{path}: {what} is not UTF-8 text (byte {e.start}: "
                       f"{raw[e.start:e.start + 1]!r})") from None
    return load_yaml(text, str(path), what)


def doc(text: str, default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING,
        key: bool = True):
    """A dataclass field with its documentation attached (shown by ``describe``). ``key=False``: a
    field that changes how a stage runs, not what it computes (its worker count: the result is the
    same up to float rounding), left out of cache keys (:func:`key_dict`)."""
    meta = {"doc": text, "key": key}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except BadInput as e:
                errors.append(str(e))
        raise BadInput(f"{where}: expected {_type_name(tp)}, got {short_repr(value)}")
    if origin is typing.Literal:
        if value not in args:
            raise BadInput(f"{where}: expected one of {list(args)}, got {short_repr(value)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise BadInput(f"{where}: expected a mapping, got {type(value).__name__}")
        return parse(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise BadInput(f"{where}: expected a list, got {short_repr(value)}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise BadInput(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise BadInput(f"{where}: expected a mapping, got {short_repr(value)}")
        return {str(k): _coerce(v, args[1] if args else Any, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise BadInput(f"{where}: expected true or false, got {short_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BadInput(f"{where}: expected an integer, got {short_repr(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadInput(f"{where}: expected a number, got {short_repr(value)}")
        if not math.isfinite(value):
            raise BadInput(f"{where}: expected a finite number, got {short_repr(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise BadInput(f"{where}: expected a string, got {short_repr(value)}")
        return value
    raise TypeError(f"unsupported recipe field type {tp!r} at {where}")


def parse(cls: type[T], data: dict[str, Any] | None, where: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, refusing unknown keys and values of the wrong type.

    Example: ``parse(Recipe, {"steps": "ten"}, "train")`` raises
    ``BadInput("train.steps: expected an integer, got 'ten'")``.
    """
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        near = ", ".join(sorted(fields))
        raise BadInput(f"{where + '.' if where else ''}{unknown[0]}: unknown key (known: {near})")
    kwargs = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise BadInput(f"{key}: required key is missing")
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except BadInput as e:
            raise BadInput(f"{where + ': ' if where else ''}{e}") from None
    return obj


def check_inputs(inputs: typing.Mapping[str, Any], stage: str, required: typing.Iterable[str],
                 optional: typing.Iterable[str] = (), prefixes: typing.Iterable[str] = ()) -> None:
    """A stage's input names, checked before anything is read: every ``required`` name present,
    and nothing but ``required``, ``optional`` and ``<prefix><id>`` names. One-line ``BadInput``.

    Example: ``check_inputs({"scene": p}, "bake", ["submodel", "scene"])`` raises
    ``BadInput("bake: missing input 'submodel' (got ['scene'])")``."""
    required, optional, prefixes = list(required), list(optional), tuple(prefixes)
    for k in required:
        if k not in inputs:
            raise BadInput(f"{stage}: missing input {short_repr(k)} (got {short_repr(sorted(inputs))})")
    known = set(required) | set(optional)
    unknown = sorted(k for k in inputs if k not in known and not k.startswith(prefixes))
    if unknown:
        expected = ", ".join([*required, *optional, *(f"{p}<id>" for p in prefixes)])
        raise BadInput(f"{stage}: unknown input {short_repr(unknown[0])} (expected {expected})")


def need(recipe: Any, ok: bool, key: str, what: str) -> None:
    """A recipe's ``validate`` check: ``need(self, self.steps >= 1, "steps", "at least 1")`` raises
    ``BadInput("steps: expected at least 1, got 0")`` when ``ok`` is false."""
    if not ok:
        raise BadInput(f"{key}: expected {what}, got {short_repr(getattr(recipe, key))}")


def load_recipe(cls: type[T], path: str | os.PathLike | None = None, sets: typing.Iterable[str] = (),
                where: str = "recipe", section: str | None = None, extra: dict[str, Any] | None = None) -> T:
    """A stage CLI's recipe: an optional YAML/JSON file of recipe keys (or a run config, whose
    ``section`` is used: ``train`` for train_block), then ``--set KEY=VALUE`` overrides (dotted keys
    reach nested recipes, values are YAML: ``--set capture.circles=2``), then ``extra`` (flags).

    Example: ``load_recipe(Recipe, None, ["steps=ten"], "train")`` raises
    ``BadInput("train.steps: expected an integer, got 'ten'")``."""
    data: dict[str, Any] = {}
    if path is not None:
        loaded = read_yaml(path, "recipe")
        if loaded is not None and not isinstance(loaded, dict):
            raise BadInput(f"{path}: expected a mapping of recipe keys")
        data = dict(loaded or {})
        # a run config (it names its source) without this stage's section means the defaults
        if section is not None and (isinstance(data.get(section), dict) or "source" in data):
            data = dict(data.get(section) or {})
        where = str(path)
    apply_sets(data, sets)
    data.update({k: v for k, v in (extra or {}).items() if v is not None})
    return parse(cls, data, where)


def apply_sets(data: dict[str, Any], sets: typing.Iterable[str]) -> dict[str, Any]:
    """Apply ``--set KEY=VALUE`` overrides to a mapping in place (and return it): dotted keys reach
    nested mappings, created when missing; values are YAML. ``apply_sets({}, ["train.steps=50"])``
    -> ``{"train": {"steps": 50}}``; ``["steps"]`` raises ``BadInput("--set steps: expected
    KEY=VALUE (e.g. steps=100)")``."""
    for item in sets:
        if "=" not in item:
            raise BadInput(f"--set {item}: expected KEY=VALUE (e.g. steps=100)")
        key, value = item.split("=", 1)
        *parents, leaf = key.strip().split(".")
        node = data
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise BadInput(f"--set {item}: {part} is not a mapping")
        node[leaf] = load_yaml(value, f"--set {item}", "value")
    return data


def add_recipe_args(ap, section: str | None = None) -> None:
    """A stage CLI's recipe flags: ``--recipe FILE`` (alias ``--config``; a run config works, its
    ``section`` is used) and repeatable ``--set KEY=VALUE``; read them with ``load_recipe``."""
    also = f" (a run config works: its '{section}' section is used)" if section else ""
    ap.add_argument("--recipe", "--config", dest="recipe", metavar="FILE", help=f"YAML/JSON file of recipe keys{also}")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a recipe key (dotted keys reach nested recipes; values are YAML; repeatable)")


def empty_output(out: str | os.PathLike) -> Path:
    """The output folder of a stage CLI: created, and refused if it already holds something."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BadInput(f"{out}: output folder is not empty")
    out.mkdir(parents=True, exist_ok=True)
    return out


@contextlib.contextmanager
def staged(out: Path) -> typing.Iterator[Path]:
    """A temporary folder beside ``out`` whose contents become ``out`` only if the block succeeds."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BadInput(f"{out}: output folder must be empty")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
        out.mkdir(exist_ok=True)
        for p in sorted(tmp.iterdir()):
            os.replace(p, out / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


#: fewest items a parallel task gets: below this, a task's start-up costs more than it saves
MIN_ITEMS_PER_TASK = 16


def task_cpus() -> int:
    """CPUs this stage may use: the orchestrator's ``CITYWEB_NUM_CPUS`` (the node's resources), else
    the machine's."""
    return max(1, int(float(os.environ.get("CITYWEB_NUM_CPUS", os.cpu_count() or 1))))


def _map_chunk(fn, chunk: list) -> list:
    return [fn(x) for x in chunk]


def parallel_map(fn: typing.Callable, items: list, min_items: int | None = None) -> list:
    """``[fn(x) for x in items]``, in order, spread over CPUs: as Ray tasks over chunks when this
    process runs inside a Ray graph (the cluster's free CPUs, not only this node's), else over a
    process pool of ``task_cpus()``; serially when there are too few items to pay for a task
    (``min_items`` each, default ``MIN_ITEMS_PER_TASK``: a caller that knows its items are cheap asks
    for more). ``fn`` must be a module-level function."""
    items = list(items)
    ray = sys.modules.get("ray")
    on_ray = ray is not None and ray.is_initialized()
    n = len(items) // max(1, MIN_ITEMS_PER_TASK if min_items is None else min_items)
    if n > 1:
        n = min(n, int(ray.cluster_resources().get("CPU", 1)) if on_ray else task_cpus())
    if n <= 1:
        return _map_chunk(fn, items)
    chunks = [items[a::n] for a in range(n)]
    if on_ray:
        task = ray.remote(num_cpus=1)(_map_chunk)
        parts = ray.get([task.remote(fn, c) for c in chunks])
    else:
        import concurrent.futures
        import multiprocessing

        with concurrent.futures.ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("fork")) as ex:
            parts = list(ex.map(_map_chunk, [fn] * n, chunks))
    out = [None] * len(items)
    for a, part in enumerate(parts):
        out[a::n] = part
    return out


def cli_result(body: typing.Callable[[], dict]) -> int:
    """Run a stage CLI's body: its metrics as one JSON line and exit 0, or ``error: <line>`` on
    stderr and exit 2 for bad input."""
    try:
        metrics = body()
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(metrics, sort_keys=True))
    return 0


def key_dict(recipe: Any) -> dict:
    """:func:`to_dict` of a recipe without its ``key=False`` fields (:func:`doc`): what enters its
    stage's cache key. ``refine``'s ``workers: 2`` and ``workers: 1`` give the same key."""
    return {f.name: to_dict(getattr(recipe, f.name)) for f in dataclasses.fields(recipe)
            if f.metadata.get("key", True)}


def to_dict(obj: Any) -> Any:
    """Plain JSON-able form of a (nested) recipe dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def describe(cls: type, indent: str = "") -> str:
    """Human-readable list of a recipe's fields, types, defaults and docs (for ``--help``)."""
    lines = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            "<factory>" if f.default_factory is not dataclasses.MISSING else "<required>")
        lines.append(f"{indent}{f.name} ({_type_name(hints[f.name])}, default {default!r}): "
                     f"{f.metadata.get('doc', '')}")
        if dataclasses.is_dataclass(hints[f.name]):
            lines.append(describe(hints[f.name], indent + "  "))
    return "\n".join(lines)


def save_tensors(path: Path | str, tensors: dict, metadata: dict[str, str] | None = None) -> None:
    """``safetensors.torch.save_file`` with the metadata keys in sorted order.

    safetensors writes the ``__metadata__`` map in hash order, which changes from process to process:
    the same tensors would give other bytes, so another digest in the store and no early cutoff.
    Reordering keys keeps the header's length, so the padding and the data offsets stay valid."""
    from safetensors.torch import save

    data = bytearray(save(tensors, metadata=metadata))
    n = int.from_bytes(data[:8], "little")
    header = json.loads(bytes(data[8:8 + n]))
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    if len(text) > n:  # never: the same keys and values, reordered
        raise RuntimeError(f"{path}: safetensors header grew when sorted")
    data[8:8 + n] = text + b" " * (n - len(text))
    Path(path).write_bytes(bytes(data))


def write_json(path: Path, obj: Any) -> None:
    """Deterministic JSON (sorted keys, no NaN): artifacts must hash the same on every run."""
    Path(path).write_text(json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n")


def read_json(path: Path, what: str = "file") -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BadInput(f"{path}: {what} not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BadInput(f"{path}: {what} is not valid JSON ({e})") from None


class Checkpointer(Protocol):
    """Where a long stage keeps its progress; a retried task resumes from ``latest()``."""

    def latest(self) -> Path | None:
        """A read-only folder holding the newest saved checkpoint, or None."""

    def save(self, step: int, folder: Path) -> None:
        """Persist ``folder`` (the stage's checkpoint files) as the checkpoint of ``step``."""

    def steps(self) -> list[int]:
        """The saved steps, oldest first."""

    def at(self, step: int) -> Path | None:
        """A read-only folder holding the checkpoint of ``step``, or None."""

    def part(self, name: str) -> "Checkpointer":
        """The checkpoints of one worker of a group (``name``: its rank and the group's size), kept
        apart from the stage's and from the other workers'; opened in the worker's process."""


class FolderCheckpointer:
    """Checkpoints as ``root/step_NNNNNNNN`` folders, made visible by an atomic rename."""

    def __init__(self, root: Path, keep: int = 2):
        self.root = Path(root)
        self.keep = keep

    def latest(self) -> Path | None:
        steps = self.steps()
        return self.at(steps[-1]) if steps else None

    def steps(self) -> list[int]:
        if not self.root.is_dir():
            return []
        return sorted(int(p.name[len("step_"):]) for p in self.root.iterdir()
                      if p.name.startswith("step_") and p.is_dir())

    def at(self, step: int) -> Path | None:
        path = self.root / f"step_{step:08d}"
        return path if path.is_dir() else None

    def part(self, name: str) -> "FolderCheckpointer":
        return FolderCheckpointer(self.root / name, self.keep)

    def save(self, step: int, folder: Path) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        final = self.root / f"step_{step:08d}"
        tmp = self.root / f".tmp_{step:08d}_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(folder, tmp)
        if final.exists():
            shutil.rmtree(tmp)
            return
        os.replace(tmp, final)
        old = sorted(p for p in self.root.iterdir() if p.name.startswith("step_"))[:-self.keep]
        for p in old:
            shutil.rmtree(p, ignore_errors=True)


# ------------------------------------------------------------------ stages that run on a group


PEAK_KEY = "worker_peak_rss_gb"  # a group stage's metric: the largest peak RSS of its workers (GB)


def workers_of(recipe) -> int:
    """The group size a stage's recipe asks for: its ``workers`` field, 1 for a stage without one."""
    return max(1, int(getattr(recipe, "workers", 1)))


@dataclasses.dataclass(frozen=True)
class GroupResources:
    """What each worker of a group asks Ray for, how often the group may restart, and whether its
    workers may sit on several nodes (``spread``: only when the stage's input and output folders are
    on a file system every node sees; otherwise the group is packed onto one node)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0
    memory_gb: float = 0.0
    max_failures: int = 2
    spread: bool = False

    ENV = "CITYWEB_GROUP"

    def to_env(self) -> str:
        return json.dumps({"num_cpus": self.num_cpus, "num_gpus": self.num_gpus, "memory_gb": self.memory_gb,
                           "max_failures": self.max_failures, "spread": self.spread})

    @classmethod
    def from_env(cls) -> "GroupResources":
        """From ``$CITYWEB_GROUP`` (set by the orchestrator from ``resources.<stage>``); standalone:
        one CPU per worker, one GPU each when CUDA is present."""
        raw = os.environ.get(cls.ENV)
        if raw:
            return cls(**json.loads(raw))
        import torch

        return cls(num_gpus=1.0 if torch.cuda.is_available() else 0.0)


class NpzWriter:
    """A deterministic .npz (fixed timestamps), written one array at a time."""

    def __init__(self, path: Path):
        self.zf = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED)

    def add(self, key: str, arr) -> None:
        import numpy as np

        info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
        info.compress_type = zipfile.ZIP_DEFLATED
        info.external_attr = 0o644 << 16
        with self.zf.open(info, "w", force_zip64=True) as f:
            np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)

    def close(self) -> None:
        self.zf.close()
