"""What the training stages share: the submodel folder, checkpoints, the training log, the set-up of
a training process (docs/design.md §6, §7).

train_block, lod_distill and refine import this module, ``workers.rays`` and ``workers.common``,
never one another; bake, package and the report read submodels through it too.

**The submodel folder** (``MODEL_FORMAT``), what every training stage writes and bake bakes:

- ``model.safetensors``: the field's and deferred MLP's weights, plus the occupancy grid
  (docs/design.md §4.3) as ``occupancy.density`` (float32) and ``occupancy.occupied`` (uint8);
- ``model.json``: architecture (``citymath.field.FieldConfig``), block id, local frame (float64
  centre, scale; docs/design.md §3.2), cell, z range, value ranges, plane axes, sampling step,
  occupancy grid, deferred MLP, metrics and recipe, and what the writing stage adds;
- ``log.jsonl``: the stage's training log (:class:`Log`).

:func:`write_submodel` writes one; :func:`load_submodel` reads it back as a ``citymath.field.SubModel``
whose occupancy is exactly the stored cells; :func:`load_block_model` also checks that it is a given
partition block's; :func:`submodel_folder` finds a block's folder inside refine's model set.

**Checkpoints** (docs/design.md §6.7): a folder holding ``state.safetensors`` (tensors and string
metadata) and the log so far, handed to the stage's ``Checkpointer``. :func:`save_state` and
:func:`read_state` move the files; :func:`adam_tensors` and :func:`restore_adam` carry Adam's moments;
:func:`save_checkpoint` and :func:`load_checkpoint` store named parameters, optimizers and extra
tensors with a JSON meta (lod_distill, refine), the parameters in shards of about
``CKPT_SHARD_BYTES`` so that the host holds one shard at a time (train_block names its tensors after
its model's state dict, one model in one file). A checkpoint that does not match is refused with a ``BadInput`` naming the file;
:func:`recipe_digest` and :func:`inputs_digest` are what it must match.

**Set-up** (docs/design.md §6.8): :func:`configure`; the schedules :func:`lr_schedule` and
:func:`level_schedule`, functions of the step alone, so that a resumed run follows them exactly.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workers.common import BadInput, Checkpointer, parse, read_json, save_tensors, to_dict, write_json

MODEL_FORMAT = "cityweb.submodel/1"
ADAM_KEYS = ("exp_avg", "exp_avg_sq", "step")
#: a trained submodel's per-image colour transforms (``citymath.appearance.AppearanceTable.to_json``),
#: present when its recipe's ``appearance`` is on; the bake never reads it (assets stay neutral)
APPEARANCE_FILE = "appearance.json"


# ---------------------------------------------------------------------------------------- set-up


def configure() -> tuple[int, torch.device]:
    """(threads, device) of a training process. Denormals flush to zero (denormal gradients slow CPU
    matrix products down); threads from ``OMP_NUM_THREADS`` (Ray sets it from ``num_cpus``), else
    the CPUs this process may run on; the device ``CITYWEB_DEVICE``, else CUDA when present."""
    torch.set_flush_denormal(True)
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    try:
        n = int(env) if env else len(os.sched_getaffinity(0))
    except (ValueError, AttributeError):
        n = os.cpu_count() or 1
    n = max(1, n)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    want = os.environ.get("CITYWEB_DEVICE", "")
    return n, torch.device(want) if want else torch.device("cuda" if torch.cuda.is_available() else "cpu")


def lr_schedule(step: int, steps: int, lr: float, lr_final: float, warmup: int) -> float:
    """Exponential decay from ``lr`` to ``lr_final`` over ``steps``, after a linear warm-up from
    ``lr / 10`` over ``warmup`` steps (docs/design.md §6.5)."""
    frac = min(1.0, step / max(1, steps))
    out = lr * (lr_final / lr) ** frac
    if warmup > 0 and step < warmup:
        out *= 0.1 + 0.9 * step / warmup
    return out


def level_schedule(step: int, steps: int, coarse_to_fine: float) -> float:
    """Fraction of the hash levels in use: from a quarter to all over the first ``coarse_to_fine``
    of the steps (docs/design.md §6.2)."""
    if coarse_to_fine <= 0:
        return 1.0
    return min(1.0, 0.25 + 0.75 * step / (coarse_to_fine * steps))


def recipe_digest(recipe: Any) -> str:
    return hashlib.sha256(json.dumps(to_dict(recipe), sort_keys=True).encode()).hexdigest()


def inputs_digest(recipe: Any, folders: dict[str, Path]) -> str:
    """What a checkpoint must match: the recipe and the model.json of every input submodel."""
    h = hashlib.sha256(recipe_digest(recipe).encode())
    for k in sorted(folders):
        h.update(k.encode())
        h.update((Path(folders[k]) / "model.json").read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------- the training log


def _json_line(obj: dict) -> str:
    return json.dumps(obj, sort_keys=True, allow_nan=False) + "\n"


class Log:
    """A stage's ``log.jsonl``: one JSON object a line (sorted keys, no NaN), flushed as written.

    Every line is also kept in ``lines`` (what a checkpoint saves); ``open`` starts the file with the
    lines so far (those of the checkpoint a run resumed from). Lines written while the log is not
    open are kept, not written."""

    def __init__(self, lines: list[dict] | None = None):
        self.lines = list(lines or [])
        self._file = None

    def open(self, path: Path) -> "Log":
        self._file = open(path, "w")
        for line in self.lines:
            self._file.write(_json_line(line))
        self._file.flush()
        return self

    def write(self, obj: dict) -> None:
        self.lines.append(dict(obj))
        if self._file is not None:
            self._file.write(_json_line(obj))
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "Log":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_log(folder: Path) -> list[dict]:
    """The lines of ``folder/log.jsonl`` ([] without one); BadInput naming the line that is not JSON."""
    lines = []
    log_path = Path(folder) / "log.jsonl"
    if log_path.is_file():
        for i, line in enumerate(log_path.read_text().splitlines()):
            if line.strip():
                try:
                    lines.append(json.loads(line))
                except json.JSONDecodeError:
                    raise BadInput(f"{log_path}:{i + 1}: not a JSON line") from None
    return lines


PROGRESS_S = 5.0  # seconds between a training loop's progress lines (CITYWEB_PROGRESS_S overrides)


class Heartbeat:
    """A training loop's progress lines in its ``log.jsonl``: ``{"event": "progress", "steps",
    "rays_per_s", "steps_per_s", "eta_s"}`` (the writer adds ``step`` and ``wall_s``), at most one
    every ``every_s`` seconds (``$CITYWEB_PROGRESS_S``, else :data:`PROGRESS_S`), so a person
    watching the run (``orchestrator.monitor``) sees it move between evaluations.

    The rates are over the wall time since the previous line, evaluations and checkpoints
    included, so the ETA is what the rest of the loop will take at that pace. Example: 2048 rays
    a step, steps 100 -> 150 in 5.0 s of a 600-step loop: 20480 rays/s, 10 steps/s, eta 45.0 s.
    A line costs one JSON write; a step that writes none costs one clock read."""

    def __init__(self, write, steps: int, rays_per_step: int, step: int = 0, every_s: float | None = None,
                 clock=time.perf_counter):
        if every_s is None:
            every_s = float(os.environ.get("CITYWEB_PROGRESS_S", PROGRESS_S))
        self.write, self.steps, self.rays_per_step, self.every_s, self.clock = write, steps, rays_per_step, every_s, clock
        self.t_last, self.step_last = clock(), step

    def __call__(self, step: int) -> None:
        now = self.clock()
        dt = now - self.t_last
        if dt < self.every_s or step <= self.step_last:
            return
        rate = (step - self.step_last) / dt
        self.write({"event": "progress", "step": step, "steps": self.steps, "steps_per_s": round(rate, 4),
                    "rays_per_s": round(rate * self.rays_per_step, 1),
                    "eta_s": round(max(self.steps - step, 0) / rate, 1)})
        self.t_last, self.step_last = now, step


# -------------------------------------------------------------------------------- the submodel


def mlp_meta(model, shared: bool | None = None) -> dict | None:
    """model.json's ``deferred_mlp``: the architecture of ``model``'s deferred MLP (None for a
    Lambertian model), with ``shared`` (whether it is refine's shared MLP) unless None."""
    if model.deferred is None:
        return None
    out = {"inputs": 34, "hidden": [model.cfg.deferred_hidden] * model.cfg.deferred_layers, "outputs": 3,
           "activation": "relu, sigmoid output", "view_encoding_degree": 4}
    if shared is not None:
        out["shared"] = shared
    return out


def partition_keys(block) -> dict:
    """model.json keys of a ``workers.partition.Block`` beyond the frame: its level and owned box
    (train_block's model.json has neither)."""
    return {"level": int(block.level), "owned": [None if v is None else float(v) for v in block.owned]}


def write_submodel(out: Path, model, block, *, stage: str, stage_version: int, metrics: dict, recipe: dict,
                   base: dict | None = None, extra: dict | None = None, log_lines: list[dict] | None = None) -> None:
    """Write ``model`` (a ``citymath.field.SubModel``) as the submodel folder ``out`` of ``block`` (id,
    local frame ``center``/``scale``, ``cell``, ``z_range``): weights with the occupancy grid and
    ``model.json``. ``base``, the source's model.json when the model comes from another stage, gives
    its other keys and the sampling keys besides the step; ``extra`` adds or replaces keys last;
    ``log.jsonl`` holds ``log_lines`` (None: the stage writes its own)."""
    from citymath.field import N_CHANNELS, PLANE_AXES, RANGE_DENSITY, RANGE_FEATURES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model.field.set_level_fraction(1.0)
    t = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    occ = model.occupancy
    t["occupancy.density"] = occ.density.detach().cpu().float().contiguous()
    t["occupancy.occupied"] = occ.occupied.to(torch.uint8).cpu().contiguous()
    save_tensors(out / "model.safetensors", t, {"format": MODEL_FORMAT, "block": block.id})
    meta = dict(base or {})
    meta.update({
        "format": MODEL_FORMAT, "stage": stage, "stage_version": stage_version, "block": block.id,
        "local_frame": {"center": [float(v) for v in block.center], "scale": float(block.scale),
                        "rule": "local = (world - center) * scale (float64 subtraction first)"},
        "cell": [float(v) for v in block.cell], "z_range": [float(v) for v in block.z_range],
        "field": model.cfg.to_json(),
        "channels": ["density", "r", "g", "b", "f0", "f1", "f2", "f3"][:N_CHANNELS],
        "range_density": list(RANGE_DENSITY), "range_features": list(RANGE_FEATURES),
        "activation": {"density": "exp(clamp(v, -14, 14) - 1)", "rgb": "sigmoid", "features": "sigmoid"},
        "plane_axes": [list(a) for a in PLANE_AXES],
        "contracted_coordinates": "MERF contraction of block-local points, [-2, 2]^3, training axes",
        "sampling": {**dict((base or {}).get("sampling", {})), "step_contracted": float(model.step)},
        "occupancy": {"resolution": occ.resolution,
                      "threshold": occ.threshold if math.isfinite(occ.threshold) else
                      float((base or {}).get("occupancy", {}).get("threshold", 0.01)),
                      "occupied_fraction": float(occ.occupied.float().mean())},
        "deferred_mlp": mlp_meta(model),
        "lambertian": model.cfg.lambertian,
        "metrics": metrics,
        "recipe": recipe,
    })
    meta.update(extra or {})
    write_json(out / "model.json", meta)
    if log_lines is not None:
        with open(out / "log.jsonl", "w") as f:
            for line in log_lines:
                f.write(_json_line(line))


def load_submodel(folder: Path | str, device: str | torch.device = "cpu"):
    """A submodel folder -> ``citymath.field.SubModel`` (eval mode, frozen: no parameter requires
    grad, so a lattice field evaluates through its tables; a stage that trains it turns that on; on
    ``device``).

    ``grid_values(p)`` / ``plane_values(k, uv)`` give the pre-activation 8 channels of the grid and of
    plane k at contracted points; ``render_rays(origins, dirs)`` renders block-local rays;
    ``model.meta`` holds the block id and local frame (``center``, ``scale``)."""
    from safetensors import SafetensorError, safe_open

    from citymath.field import FieldConfig, SubModel

    folder = Path(folder)
    meta = read_json(folder / "model.json", "model.json")
    if meta.get("format") != MODEL_FORMAT:
        raise BadInput(f"{folder / 'model.json'}: format {meta.get('format')!r}, expected {MODEL_FORMAT!r}")
    try:
        cfg = parse(FieldConfig, meta["field"], "field")
        occ_meta = meta["occupancy"]
        model = SubModel(cfg, int(occ_meta["resolution"]), float(meta["sampling"]["step_contracted"]),
                         float(occ_meta["threshold"]),
                         meta={"block": meta["block"], "center": meta["local_frame"]["center"],
                               "scale": meta["local_frame"]["scale"], "cell": meta.get("cell"),
                               "z_range": meta.get("z_range")})
    except (KeyError, TypeError) as e:
        raise BadInput(f"{folder / 'model.json'}: missing or malformed key {e}") from None
    path = folder / "model.safetensors"
    try:
        with safe_open(str(path), framework="pt") as f:
            t = {k: f.get_tensor(k) for k in f.keys()}
    except FileNotFoundError:
        raise BadInput(f"{path}: model weights not found") from None
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise BadInput(f"{path}: not readable ({type(e).__name__}: {e})") from None
    occ = {k: t.pop(k) for k in list(t) if k.startswith("occupancy.")}
    try:
        model.load_state_dict(t)
    except RuntimeError as e:
        raise BadInput(f"{path}: weights do not match model.json ({str(e).splitlines()[0]})") from None
    o = model.occupancy
    if "occupancy.density" in occ:
        o.density = occ["occupancy.density"].float()
    if "occupancy.occupied" in occ:
        o.set_occupied(occ["occupancy.occupied"].bool())
    freeze(model)
    return model.to(device)


def load_block_model(folder: Path, block, where: str, device) -> Any:
    """:func:`load_submodel` of partition block ``block``, checked to be its (id and local frame);
    ``where`` names the input in the error."""
    m = load_submodel(folder, device)
    got = m.meta.get("block")
    if got != block.id:
        raise BadInput(f"{Path(folder) / 'model.json'}: block {got!r}, expected {block.id!r} (input {where})")
    c = np.asarray(m.meta.get("center"), dtype=np.float64)
    if c.shape != (3,) or not np.allclose(c, block.center, rtol=0, atol=1e-6 * max(1.0, float(np.abs(c).max()))) \
            or not math.isclose(float(m.meta.get("scale")), block.scale, rel_tol=1e-9):
        raise BadInput(f"{Path(folder) / 'model.json'}: local frame differs from the partition's for block "
                       f"{block.id!r} (input {where})")
    return m


def read_appearance(folder: Path) -> dict | None:
    """A submodel folder's :data:`APPEARANCE_FILE`, or None where its training had none."""
    path = Path(folder) / APPEARANCE_FILE
    return read_json(path, APPEARANCE_FILE) if path.exists() else None


def submodel_folder(models_dir: Path | str, block_id: str | None = None) -> Path:
    """The submodel folder of ``block_id``: inside a model set (``blocks/<id>/``), or ``models_dir``
    itself when it is a single submodel folder (a scene with no refine). BadInput otherwise."""
    root = Path(models_dir)
    if (root / "model.json").is_file():
        if block_id is not None:
            got = read_json(root / "model.json", "model.json").get("block")
            if got != block_id:
                raise BadInput(f"{root / 'model.json'}: block {got!r}, expected {block_id!r}")
        return root
    if (root / "blocks").is_dir():
        if block_id is None:
            raise BadInput(f"{root}: a model set; name the block")
        sub = root / "blocks" / block_id
        if not (sub / "model.json").is_file():
            have = sorted(p.name for p in (root / "blocks").iterdir() if p.is_dir())
            raise BadInput(f"{root}: model set has no block {block_id!r} (blocks: {', '.join(have)})")
        return sub
    raise BadInput(f"{root}: neither a submodel folder (model.json) nor a model set (blocks/)")


def parse_models(items: list[str], flag: str, folder: Path | None = None) -> dict[str, Path]:
    """A stage CLI's submodel arguments: ``ID=FOLDER`` items, plus every ``<id>/`` submodel folder
    inside ``folder``."""
    out = {}
    for it in items:
        if "=" not in it:
            raise BadInput(f"{flag} {it!r}: expected ID=FOLDER")
        k, v = it.split("=", 1)
        out[k] = Path(v)
    if folder is not None:
        for p in sorted(Path(folder).iterdir()):
            if (p / "model.json").is_file():
                out.setdefault(p.name, p)
    return out


def placed(block, model, keep=None):
    """``citymath.composite.Placed`` of a partition block (frame and owned box from the partition)."""
    from citymath.composite import Placed

    return Placed(model, block.center, block.scale, block.owned, block.id, keep)


def freeze(model) -> None:
    model.requires_grad_(False)
    model.eval()


# ------------------------------------------------------------------------------------- checkpoints


def save_state(ckpt: Checkpointer, step: int, tensors: dict[str, torch.Tensor], metadata: dict[str, str],
               log_lines: list[dict], prefix: str) -> None:
    """Save a checkpoint of ``step``: ``state.safetensors`` (``tensors``, string ``metadata``) and
    ``log.jsonl`` in a temporary folder (named with ``prefix``) that ``ckpt`` persists."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        save_tensors(Path(tmp) / "state.safetensors", tensors, metadata)
        with open(Path(tmp) / "log.jsonl", "w") as f:
            for line in log_lines:
                f.write(_json_line(line))
        ckpt.save(step, Path(tmp))


def read_state(folder: Path, fmt: str) -> tuple[Path, dict, dict[str, torch.Tensor]]:
    """(path, meta, tensors) of a checkpoint folder's ``state.safetensors``: ``meta`` is its string
    metadata, or the JSON object of its one ``meta`` entry (:func:`save_checkpoint`'s layout).
    BadInput naming the file when it is missing, unreadable or not of format ``fmt``."""
    from safetensors import SafetensorError, safe_open

    path = Path(folder) / "state.safetensors"
    if not path.is_file():
        raise BadInput(f"{path}: checkpoint file missing")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        if "meta" in meta:
            meta = json.loads(meta["meta"])
    except (SafetensorError, OSError, ValueError, RuntimeError, json.JSONDecodeError) as e:
        raise BadInput(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if meta.get("format") != fmt:
        raise BadInput(f"{path}: checkpoint format {meta.get('format')!r}, expected {fmt!r}")
    return path, meta, tensors


def adam_tensors(opt, names: dict[int, str], prefix: str) -> dict[str, torch.Tensor]:
    """Adam's state of every parameter of ``opt`` as tensors ``<prefix><name>.<key>`` (``names``:
    ``id(parameter)`` -> name)."""
    t = {}
    for group in opt.param_groups:
        for p in group["params"]:
            t.update(_adam_of(opt, p, f"{prefix}{names[id(p)]}"))
    return t


def _adam_of(opt, p: torch.Tensor, name: str) -> dict[str, torch.Tensor]:
    """Adam's state of one parameter ``p`` of ``opt`` as host tensors ``<name>.<key>`` ({} before its
    first step)."""
    st = opt.state.get(p, {})
    out = {}
    for k in ADAM_KEYS:
        if k in st:
            v = st[k] if torch.is_tensor(st[k]) else torch.tensor(float(st[k]))
            out[f"{name}.{k}"] = v.detach().cpu().contiguous().clone()
    return out


def restore_adam(opt, names: dict[int, str], tensors: dict[str, torch.Tensor], prefix: str, path: Path) -> None:
    """Adam's state of ``opt`` from :func:`adam_tensors`' tensors (a parameter without them starts
    afresh); BadInput naming ``path`` for a moment of the wrong shape."""
    for group in opt.param_groups:
        for p in group["params"]:
            n = names[id(p)]
            keys = [f"{prefix}{n}.{k}" for k in ADAM_KEYS]
            if all(k in tensors for k in keys):
                ea, eq, st = (tensors[k] for k in keys)
                if tuple(ea.shape) != tuple(p.shape) or tuple(eq.shape) != tuple(p.shape):
                    raise BadInput(f"{path}: optimizer state of {n} has shape {tuple(ea.shape)}, expected "
                                   f"{tuple(p.shape)}")
                opt.state[p] = {"step": st.clone(), "exp_avg": ea.to(p.device).clone(),
                                "exp_avg_sq": eq.to(p.device).clone()}


#: host bytes a checkpoint gathers at a time: the parameters and Adam moments go to files of about
#: this size, one after another, so saving or resuming refine's whole model set (283 GB at campus
#: scale) never holds more than one shard on the host
CKPT_SHARD_BYTES = 1 << 30


def save_checkpoint(ckpt: Checkpointer, step: int, params: dict[str, torch.Tensor], opts: list, extra: dict,
                    meta: dict, log_lines: list[dict], prefix: str, shard_bytes: int = CKPT_SHARD_BYTES) -> None:
    """Checkpoint of named parameters (``param.<name>``), the Adam state of each of ``opts``
    (``optim<i>.<name>.<key>``), ``extra`` tensors (``extra.<key>``) and the JSON ``meta`` (with
    ``format`` and ``recipe_sha256``, what :func:`load_checkpoint` checks).

    Parameters with their moments fill ``state-00001.safetensors``, ``state-00002...`` up to about
    ``shard_bytes`` each (a parameter is never split), gathered to the host one shard at a time;
    ``state.safetensors`` holds ``extra`` and ``meta`` with the shard count (``"shards"``). A shard
    closes once it reaches the limit, so it holds at most the limit plus one parameter: 0.4 GB
    parameters (moments included) and a 1 GB limit give shards of three (1.2 GB)."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        shard: dict[str, torch.Tensor] = {}
        size, n = 0, 0
        for name, p in params.items():
            t = {f"param.{name}": p.detach().cpu().contiguous()}
            for oi, opt in enumerate(opts):
                t.update(_adam_of(opt, p, f"optim{oi}.{name}"))
            shard.update(t)
            size += sum(v.numel() * v.element_size() for v in t.values())
            if size >= shard_bytes:
                n += 1
                save_tensors(Path(tmp) / f"state-{n:05d}.safetensors", shard)
                shard, size = {}, 0
        if shard:
            n += 1
            save_tensors(Path(tmp) / f"state-{n:05d}.safetensors", shard)
            shard = {}
        head = {f"extra.{k}": v.detach().cpu().contiguous() for k, v in extra.items()}
        save_tensors(Path(tmp) / "state.safetensors", head, {"meta": json.dumps({**meta, "shards": n}, sort_keys=True)})
        with open(Path(tmp) / "log.jsonl", "w") as f:
            for line in log_lines:
                f.write(_json_line(line))
        ckpt.save(step, Path(tmp))


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Every tensor of one checkpoint shard; BadInput naming it when missing or unreadable."""
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise BadInput(f"{path}: checkpoint shard missing")
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise BadInput(f"{path}: not a readable checkpoint shard ({type(e).__name__}: {e})") from None


def load_checkpoint(folder: Path, params: dict[str, torch.Tensor], opts: list, fmt: str,
                    digest: str) -> tuple[dict, dict, list]:
    """Restore a :func:`save_checkpoint` into ``params`` (in place) and ``opts``, one shard at a
    time: (meta, extra tensors, log lines). BadInput naming the file unless it is of format ``fmt``
    for ``digest`` and holds every parameter. (A checkpoint written before shards keeps everything
    in ``state.safetensors``; it reads the same way.)"""
    path, meta, head = read_state(folder, fmt)
    if meta.get("recipe_sha256") != digest:
        raise BadInput(f"{path}: checkpoint was written for another recipe or inputs "
                       f"({str(meta.get('recipe_sha256'))[:12]}, expected {digest[:12]})")
    names = {id(p): n for n, p in params.items()}
    restored: set[str] = set()

    def apply(t: dict[str, torch.Tensor], where: Path) -> None:
        with torch.no_grad():
            for n, p in params.items():
                v = t.get(f"param.{n}")
                if v is None:
                    continue
                if tuple(v.shape) != tuple(p.shape):
                    raise BadInput(f"{where}: tensor {n} has shape {tuple(v.shape)}, expected {tuple(p.shape)}")
                p.copy_(v.to(p.device, p.dtype))
                restored.add(n)
        for oi, opt in enumerate(opts):
            restore_adam(opt, names, t, f"optim{oi}.", where)

    apply(head, path)
    try:
        shards = int(meta.get("shards", 0))
    except (TypeError, ValueError):
        raise BadInput(f"{path}: damaged checkpoint (shards {meta.get('shards')!r})") from None
    for i in range(1, shards + 1):
        shard = Path(folder) / f"state-{i:05d}.safetensors"
        apply(_read_tensors(shard), shard)
    missing = [n for n in params if n not in restored]
    if missing:
        raise BadInput(f"{path}: damaged checkpoint (missing 'param.{missing[0]}')")
    extra = {k[len("extra."):]: v for k, v in head.items() if k.startswith("extra.")}
    return meta, extra, read_log(folder)


