"""Stage ``gather``: the data that trains one level-0 block, cut out of the whole scene (docs/design.md §7.1, §2.7).

Inputs: ``scene`` (workers.ingest) and ``partition`` (workers.partition) folders, the block id in
``recipe.block``. Output: the block's data folder (``workers.blockdata.BlockData``: ``data.json`` and a
deterministic ``data.npz``): the masked pixels of the cameras that see the block (within the train
recipe's pixel cache), their sparse depth targets and near bounds, the held-out views' pixels, and the
occupancy prior the sparse points give the block's grid.

The stage is cheap (no training) and exists for the cache: train_block reads only this folder, so its
key hashes the block's data instead of the whole scene. Add photos that do not see a block (under a
pinned frame, ``ingest.frame_from``) and every gather reruns, but that block's folder comes out
byte-identical, so its train_block is a cache hit. New sparse points elsewhere still reach a block's
data (its prior's far field, its photos' near bounds, the depth targets of rays that end beyond it),
so under a pinned frame the orchestrator also gives the earlier run's data of the block (optional
input ``earlier``): when the block's own content is as it was (``blockdata.same_own_content``: its
prism, photos, pixels, held-out views and the sparse points in its prism), that data is the output,
byte for byte. The viewer composites each block only inside the prism it owns, so what the rest of
the scene lends a block only helps it train (docs/design.md §2.7).

Its recipe is the train recipe's fields that decide the data (``workers.blockdata.RECIPE_FIELDS``);
the orchestrator copies them from ``train`` (:func:`from_train`), so a change of the training steps
leaves the gathered data's key alone.
"""

from __future__ import annotations

import argparse
import shutil
from dataclasses import dataclass
from pathlib import Path

from workers.blockdata import DATA_JSON, DATA_NPZ, BlockData, gather, recipe_fields, same_own_content
from workers.common import (BadInput, Checkpointer, add_recipe_args, check_inputs, cli_result, describe, doc,
                            empty_output, load_recipe, need)

STAGE = "gather"
VERSION = 2  # 2: own_points_sha256, no scene point count; input earlier


@dataclass(frozen=True)
class Recipe:
    """The train recipe's fields that decide a block's data (same names, same defaults as ``train``)."""

    block: str = doc("the level-0 block whose data to gather", "")
    occupancy_resolution: int = doc("train.occupancy_resolution: cells per axis of the prior's grid", 128)
    prior_margin: float = doc("train.prior_margin: margin above the points' height field, in occupancy "
                              "cells of the core cube", 2.0)
    prior_radius: float = doc("train.prior_radius: radius of the height field's max filter, in occupancy "
                              "cells of the core cube", 3.0)
    pixel_cache_mb: float = doc("train.pixel_cache_mb: memory for the training pixels (7 bytes each); "
                                "more pixels: a seeded uniform subset", 4096.0)
    seed: int = doc("train.seed: the seed of that subset", 0)

    def validate(self) -> None:
        need(self, self.occupancy_resolution >= 4 and self.occupancy_resolution % 2 == 0, "occupancy_resolution",
             "an even number >= 4")
        need(self, self.prior_margin >= 0 and self.prior_radius >= 0, "prior_margin", "margins >= 0")
        need(self, self.pixel_cache_mb > 0, "pixel_cache_mb", "> 0")


def from_train(train, block: str) -> Recipe:
    """The gather recipe of ``block`` from a train_block recipe (its ``workers.blockdata.RECIPE_FIELDS``)."""
    return Recipe(block=block, **recipe_fields(train))


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    """Gather the block's data into ``out``; returns its counts."""
    check_inputs(inputs, "gather", ["scene", "partition"], optional=["earlier"])
    if not recipe.block:
        raise BadInput("block: required (the id of the block whose data to gather)")
    data = gather(Path(inputs["scene"]), Path(inputs["partition"]), recipe.block, recipe, log=lambda s: None)
    kept = False
    if "earlier" in inputs:  # a visit back: a block whose own content is as it was keeps its data
        before = BlockData.load(Path(inputs["earlier"]))
        if before.info.id != recipe.block:
            raise BadInput(f"{Path(inputs['earlier'])}: data of block {before.info.id!r}, expected {recipe.block!r}")
        kept = same_own_content(data, before)
    if kept:
        for f in (DATA_JSON, DATA_NPZ):
            shutil.copyfile(Path(inputs["earlier"]) / f, Path(out) / f)
    else:
        data.save(Path(out))
    px = data.rays.pixels
    return {"block": recipe.block, "kept_earlier": kept, "train_rays": len(data.rays), "cameras": len(px.cams),
            "depth_targets": len(data.rays.depth_idx), "eval_views": len(data.evals),
            "prior_occupied": float(data.prior.float().mean())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.gather", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Gather the data that trains one block (its rays, held-out views and geometry prior) "
                    "into a folder that python -m workers.train_block --data reads.",
        epilog="recipe keys (YAML mapping; in a run config they are train's):\n" + describe(Recipe, "  "))
    ap.add_argument("--scene", required=True, type=Path, help="scene folder (workers.ingest)")
    ap.add_argument("--partition", required=True, type=Path, help="partition folder (workers.partition)")
    ap.add_argument("--block", required=True, help="block id")
    ap.add_argument("--out", required=True, type=Path, help="output folder (created; must be empty)")
    ap.add_argument("--earlier", type=Path, help="the block's data from an earlier run on the same grid: kept "
                                                 "when the block's own content is as it was")
    add_recipe_args(ap)
    args = ap.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, "gather", extra={"block": args.block})
        inputs = {"scene": args.scene, "partition": args.partition, **({"earlier": args.earlier} if args.earlier else {})}
        return run(recipe, inputs, empty_output(args.out))

    return cli_result(body)


if __name__ == "__main__":
    raise SystemExit(main())
