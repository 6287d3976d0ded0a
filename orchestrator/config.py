"""The run configuration: one YAML file, typed, every field documented.

Stage recipes are the workers' own ``Recipe`` dataclasses, so a key means the same thing to
``python -m orchestrator run`` and to ``python -m workers.X``. Everything that is not a recipe
(where the data is, the store, Ray, resources) lives here and never enters a cache key.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from workers import bake, ingest, lod_distill, package, partition, refine, sfm, synth, train_block, viewer_check
from workers.common import BadInput, apply_sets, doc, need, parse, read_yaml, short_repr

#: A run name becomes part of run ids (store file names) and of the ``scenes/<name>`` folder.
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")

#: Most level-0 blocks a run may have: ``plan`` expands and schedules 100,000 blocks (about 270,000
#: graph nodes with their coarse levels and bakes) in about half a minute on one core; ten times
#: that takes minutes and gigabytes before the first task (workers.partition allows 1024 x 1024).
MAX_BLOCKS = 100_000


@dataclass(frozen=True)
class Source:
    """Where the photos come from."""

    kind: Literal["synth", "colmap", "transforms", "images"] = doc(
        "synth: generate the procedural city; colmap: a COLMAP model (binary or text) with an image "
        "folder; transforms: a nerfstudio transforms.json with an image folder; images: photos "
        "without poses (a folder of them, or one holding images/), posed by the sfm stage", "synth")
    path: str | None = doc("dataset folder (colmap/transforms/images), relative to the config file", None)
    synth: synth.Recipe = doc("procedural city recipe (kind: synth)", default_factory=synth.Recipe)
    sfm: sfm.Recipe = doc("structure from motion recipe (kind: images)", default_factory=sfm.Recipe)

    def validate(self):
        if self.kind != "synth" and not self.path:
            raise BadInput(f"path: required when kind is {short_repr(self.kind)}")


@dataclass(frozen=True)
class Resources:
    """What one task of a stage asks Ray for; never part of a cache key."""

    num_cpus: float = doc("CPU cores per task (also the torch thread count)", 1.0)
    num_gpus: float = doc("GPUs per task (0 on CPU-only machines)", 0.0)
    memory_gb: float = doc("memory reserved per task, GiB (0: no reservation)", 0.0)
    max_retries: int = doc("retries after a worker or node dies (resumes from the last checkpoint)", 2)

    def validate(self):
        need(self, self.num_cpus > 0, "num_cpus", "a positive number")
        for key in ("num_gpus", "memory_gb", "max_retries"):
            need(self, getattr(self, key) >= 0, key, "at least 0")


@dataclass(frozen=True)
class StageResources:
    """Resources per stage."""

    synth: Resources = doc("procedural city", default_factory=Resources)
    sfm: Resources = doc("structure from motion on the photos (its CPUs are SIFT's and the mapper's "
                         "threads)", default_factory=Resources)
    ingest: Resources = doc("ingest", default_factory=Resources)
    partition: Resources = doc("partition", default_factory=Resources)
    gather: Resources = doc("one block's data cut out of the scene for its training", default_factory=Resources)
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

    def validate(self):
        need(self, bool(self.url.strip()), "url", "a local path or an fsspec URL")
        need(self, self.keep_runs >= 0, "keep_runs", "at least 0")


@dataclass(frozen=True)
class RayConfig:
    """How the driver reaches Ray."""

    address: str = doc("'local': start an embedded single-node Ray; 'auto': join the cluster "
                       "(what `ray job submit` gives); or a ray:// address", "local")
    num_cpus: int | None = doc("CPUs of the embedded Ray (local mode; default: all)", None)
    num_gpus: int | None = doc("GPUs of the embedded Ray (local mode; default: detected)", None)
    dashboard: bool = doc("start the dashboard with the embedded Ray (bound to 127.0.0.1)", True)

    def validate(self):
        need(self, self.num_cpus is None or self.num_cpus >= 1, "num_cpus", "at least 1 (or unset: all)")
        need(self, self.num_gpus is None or self.num_gpus >= 0, "num_gpus", "at least 0 (or unset: detected)")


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
        need(self, NAME.fullmatch(self.name) is not None, "name",
             "letters, digits, '.', '_' or '-', starting with a letter or digit, at most 64 (it names "
             "run records and the scenes/ folder)")
        grid = self.partition.grid
        if grid is not None and grid[0] * grid[1] > MAX_BLOCKS:
            raise BadInput(f"partition.grid: expected at most {MAX_BLOCKS} blocks (what plan and run "
                           f"schedule in about half a minute), got {list(grid)}: {grid[0] * grid[1]} blocks")
        if self.browser_check == "on":  # refused with the config, before a store or Ray is touched
            ok, why = viewer_check.available()
            if not ok:
                raise BadInput(f"browser_check: on, but {why}")


def load(path: str | Path, store: str | None = None, sets: tuple[str, ...] | list[str] = ()) -> tuple[Config, Path]:
    """Read a config file; returns the config and the folder relative paths are resolved from.

    ``store`` (the CLI's ``--store``) replaces ``store.url``; a relative path is taken from the
    current directory, where the user typed it, not from the config's folder. ``sets`` (``run
    --set KEY=VALUE``, ``workers.common.apply_sets``) override the file's keys before the config
    is checked, so a bad override is the same clear error as a bad key in the file, and the
    recipes it changes key their nodes like any edit of the file."""
    path = Path(path)
    data = read_yaml(path, "config")
    if data is None:  # an empty file would run the demo city into a new store
        raise BadInput(f"{path}: empty config (expected a mapping of sections: name, source, store, ...)")
    if not isinstance(data, dict):
        raise BadInput(f"{path}: expected a mapping at the top level")
    apply_sets(data, sets)
    try:
        cfg = parse(Config, data)
        if store is not None:
            url = store if "://" in store else str(Path(store).resolve())
            cfg = dataclasses.replace(cfg, store=dataclasses.replace(cfg.store, url=url))
        _check_store(store_location(cfg, path.resolve().parent))
    except BadInput as e:
        raise BadInput(f"{path}: {e}") from None
    return cfg, path.resolve().parent


def store_location(cfg: Config, base: Path) -> str:
    """The store as the CLI opens it: a local path resolved against the config's folder, or the URL."""
    url = cfg.store.url
    return url if "://" in url else str((base / url).resolve())


def _check_store(url: str) -> None:
    """Refuse, before anything is opened, a store that cannot be one: a local path through a file,
    an fsspec protocol that does not exist or whose package is not installed."""
    if url.startswith("file://") or "://" not in url:
        root = Path(url.removeprefix("file://"))
        copy = ray_job_copy(root)
        if copy is not None:
            raise BadInput(
                f"store.url: {root} lies in Ray's temporary copy of the job's working dir ({copy}), "
                "which goes with the Ray session: pass --store with an absolute path (ray job submit "
                "--working-dir . -- python -m orchestrator run CONFIG --store \"$PWD/configs/.store\") "
                "or a shared URL such as s3://bucket/cityweb")
        _check_store_folder(root)
        return
    import fsspec

    proto = url.split("://", 1)[0]
    try:
        fsspec.get_filesystem_class(proto)
    except ValueError:
        raise BadInput(f"store.url: unknown protocol {short_repr(proto)} in {short_repr(url)} (expected a "
                       "local path, file://, or an fsspec protocol such as s3://, gs://, memory://)") from None
    except ImportError as e:
        raise BadInput(f"store.url: protocol {short_repr(proto)} needs a package that is not installed "
                       f"({str(e).splitlines()[0][:80]})") from None


def ray_job_copy(path: Path) -> Path | None:
    """The folder of Ray's uploaded copy of a job's working dir that ``path`` lies in, if any
    (``<ray temp>/session_*/runtime_resources/working_dir_files/_ray_pkg_<hash>``): under
    ``ray job submit --working-dir``, relative paths resolve there, and it is deleted with the session."""
    parts = Path(path).parts
    for i, part in enumerate(parts):
        if part.startswith("_ray_pkg_") and "runtime_resources" in parts[:i]:
            return Path(*parts[:i + 1])
    return None


def _check_store_folder(root: Path) -> None:
    """The store folder, or the nearest existing folder above it, must be a folder."""
    for p in (root, *root.parents):
        if p.exists():
            if not p.is_dir():
                raise BadInput(f"store.url: {p} is a file, expected a folder for the store")
            return
