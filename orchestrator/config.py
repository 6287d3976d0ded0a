"""The run configuration: one YAML file, typed, every field documented.

Stage recipes are the workers' own ``Recipe`` dataclasses, so a key means the same thing to
``python -m orchestrator run`` and to ``python -m workers.X``. Everything that is not a recipe
(where the data is, the store, Ray, resources) lives here and never enters a cache key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import yaml

from workers import bake, ingest, lod_distill, package, partition, refine, synth, train_block, viewer_check
from workers.common import BadInput, doc, parse


@dataclass(frozen=True)
class Source:
    """Where the photos come from."""

    kind: Literal["synth", "colmap", "transforms"] = doc(
        "synth: generate the procedural city; colmap: a COLMAP model (binary or text) with an image "
        "folder; transforms: a nerfstudio transforms.json with an image folder", "synth")
    path: str | None = doc("dataset folder (colmap/transforms), relative to the config file", None)
    synth: synth.Recipe = doc("procedural city recipe (kind: synth)", default_factory=synth.Recipe)

    def validate(self):
        if self.kind != "synth" and not self.path:
            raise BadInput(f"path: required when kind is {self.kind!r}")


@dataclass(frozen=True)
class Resources:
    """What one task of a stage asks Ray for; never part of a cache key."""

    num_cpus: float = doc("CPU cores per task (also the torch thread count)", 1.0)
    num_gpus: float = doc("GPUs per task (0 on CPU-only machines)", 0.0)
    memory_gb: float = doc("memory reserved per task, GiB (0: no reservation)", 0.0)
    max_retries: int = doc("retries after a worker or node dies (resumes from the last checkpoint)", 2)

    def validate(self):
        if self.num_cpus <= 0 or self.num_gpus < 0 or self.memory_gb < 0 or self.max_retries < 0:
            raise BadInput(f"expected positive resources, got {self}")


@dataclass(frozen=True)
class StageResources:
    """Resources per stage."""

    synth: Resources = doc("procedural city", default_factory=Resources)
    ingest: Resources = doc("ingest", default_factory=Resources)
    partition: Resources = doc("partition", default_factory=Resources)
    train_block: Resources = doc("one block's training task", default_factory=Resources)
    lod_distill: Resources = doc("one coarse block's distillation task", default_factory=Resources)
    refine: Resources = doc("the joint refinement (one gang-scheduled task)",
                            default_factory=Resources)
    bake: Resources = doc("one block's bake task", default_factory=Resources)
    package: Resources = doc("scene manifest and viewer folder", default_factory=Resources)
    viewer_check: Resources = doc("the packaged scene in headless Chromium", default_factory=Resources)


@dataclass(frozen=True)
class StoreConfig:
    """The content-addressed artifact store."""

    url: str = doc("local path (relative to the config file) or fsspec URL (s3://, gs://, file://)",
                   ".store")
    shared: bool = doc("the path is on a file system every node sees (required on multi-node "
                       "clusters for local paths)", False)
    keep_runs: int = doc("gc keeps the artifacts of the last N runs", 5)


@dataclass(frozen=True)
class RayConfig:
    """How the driver reaches Ray."""

    address: str = doc("'local': start an embedded single-node Ray; 'auto': join the cluster "
                       "(what `ray job submit` gives); or a ray:// address", "local")
    num_cpus: int | None = doc("CPUs of the embedded Ray (local mode; default: all)", None)
    num_gpus: int | None = doc("GPUs of the embedded Ray (local mode; default: detected)", None)
    dashboard: bool = doc("start the dashboard with the embedded Ray (bound to 127.0.0.1)", True)


@dataclass(frozen=True)
class Config:
    """A run: data source, stage recipes, store, Ray and resources."""

    name: str = doc("run name, used for the run record and the output folder", "run")
    source: Source = doc("where the photos come from", default_factory=Source)
    ingest: ingest.Recipe = doc("ingest recipe", default_factory=ingest.Recipe)
    partition: partition.Recipe = doc("block grid recipe", default_factory=partition.Recipe)
    train: train_block.Recipe = doc("per-block training recipe (the block id is filled in per "
                                    "task)", default_factory=train_block.Recipe)
    lod: lod_distill.Recipe = doc("coarse levels: distillation recipe (the block id is filled in per "
                                  "task)", default_factory=lod_distill.Recipe)
    refine: refine.Recipe = doc("joint refinement with one shared deferred MLP",
                                default_factory=refine.Recipe)
    bake: bake.Recipe = doc("bake to web assets (the block id is filled in per task)",
                            default_factory=bake.Recipe)
    package: package.Recipe = doc("scene manifest and viewer folder",
                                  default_factory=package.Recipe)
    viewer_check: viewer_check.Recipe = doc("the packaged scene in the WebGL2 viewer against the "
                                            "reference renderer", default_factory=viewer_check.Recipe)
    browser_check: Literal["auto", "on", "off"] = doc(
        "run viewer_check: auto (when Chromium and Playwright are here, else left out), on (refuse "
        "to start without them), off", "auto")
    store: StoreConfig = doc("artifact store", default_factory=StoreConfig)
    ray: RayConfig = doc("Ray connection", default_factory=RayConfig)
    resources: StageResources = doc("resources per stage", default_factory=StageResources)

    def validate(self):
        if self.browser_check == "on":  # refused with the config, before a store or Ray is touched
            ok, why = viewer_check.available()
            if not ok:
                raise BadInput(f"browser_check: on, but {why}")


def load(path: str | Path) -> tuple[Config, Path]:
    """Read a config file; returns the config and the folder relative paths are resolved from."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise BadInput(f"{path}: cannot read config ({e.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        where = getattr(e, "problem_mark", None)
        at = f" at line {where.line + 1}" if where else ""
        raise BadInput(f"{path}: not valid YAML{at}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise BadInput(f"{path}: expected a mapping at the top level")
    try:
        return parse(Config, data), path.resolve().parent
    except BadInput as e:
        raise BadInput(f"{path}: {e}") from None
