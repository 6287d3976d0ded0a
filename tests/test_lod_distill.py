"""lod_distill: the planner's coarse-block list, distillation from frozen children (no gradient
reaches a teacher), the output submodel folder, checkpoints, a one-block scene, bad input.

The children are tiny untrained submodels (written in train_block's folder format), so the tests
check the stage's contracts, not its quality (that is measured on toycity, see docs)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import aerial_world, write_capture
from orchestrator import plan as planmod
from workers import ingest, lod_distill as ld, partition
from workers.common import BadInput, FolderCheckpointer, parse
from workers.submodel import load_submodel, write_submodel

TINY_FIELD = dict(grid_resolution=16, triplane_resolution=16, grid_levels=2, grid_log2_hashmap_size=8,
                  grid_base_resolution=4, plane_levels=2, plane_log2_hashmap_size=8, plane_base_resolution=4,
                  mlp_width=8, init_density=2.0)
FAST = dict(steps=3, rays_per_batch=64, target_pool=128, points_per_batch=64, random_points=32, eval_max_views=1,
            ckpt_every=0)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_submodel(block, seed: int):
    from citymath.field import FieldConfig, SubModel

    torch.manual_seed(seed)
    m = SubModel(FieldConfig(**TINY_FIELD), occupancy_resolution=8, step=4.0 / 16,
                 meta={"block": block.id, "center": list(block.center), "scale": block.scale})
    m.occupancy.seed[:] = True
    m.occupancy.refresh()
    return m


def write_tiny(folder: Path, block, seed: int, stage="train_block") -> Path:
    write_submodel(folder, tiny_submodel(block, seed), block, stage=stage, stage_version=1,
                   metrics={"psnr": None}, recipe={}, log_lines=[{"step": 0, "wall_s": 0.0}])
    return folder


def build_chain(root: Path, grid) -> dict:
    """A tiny ingested aerial scene, its partition (all LOD levels) and tiny submodels of every block."""
    cap = write_capture(root / "src", aerial_world(size=(16, 12)))
    ingest.run(ingest.Recipe(), {"source": cap.path}, root / "scene")
    rec = {"min_block_pixels": 2.0, "min_rays_per_camera": 8, "lod": "full"}
    if grid is not None:
        rec["grid"] = list(grid)
    partition.run(parse(partition.Recipe, rec, "p"), {"scene": root / "scene"}, root / "part")
    part = partition.Partition.load(root / "part")
    models = {b.id: write_tiny(root / "models" / b.id, b, k) for k, b in enumerate(part.blocks)}
    return {"root": root, "scene": root / "scene", "partition": root / "part", "part": part, "models": models}


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    torch.set_num_threads(1)
    return build_chain(tmp_path_factory.mktemp("lodchain"), (2, 1))


@pytest.fixture(scope="module")
def one_block(tmp_path_factory):
    torch.set_num_threads(1)
    return build_chain(tmp_path_factory.mktemp("onechain"), None)


def inputs_for(chain, block_id: str) -> dict:
    b = chain["part"].block(block_id)
    return {"scene": chain["scene"], "partition": chain["partition"],
            **{f"child:{c}": chain["models"][c] for c in b.children}}


# ----------------------------------------------------------------------------------- the planner


def test_coarse_blocks_and_graph_nodes(chain):
    part = chain["part"]
    assert [lv.level for lv in part.levels] == [0, 1]
    cb = planmod.coarse_blocks(part)
    assert cb == [{"id": "L1_0_0", "level": 1, "children": ["L0_0_0", "L0_1_0"]}]
    # the same from the partition.json dict and from the folder (what the planner has in hand)
    assert planmod.coarse_blocks(json.loads((chain["partition"] / "partition.json").read_text())) == cb
    assert planmod.coarse_blocks(chain["partition"]) == cb
    nodes = planmod.lod_nodes(part)
    assert nodes == [{"name": "lod_distill[L1_0_0]", "block": "L1_0_0", "level": 1,
                      "inputs": {"scene": "ingest", "partition": "partition", "child:L0_0_0": "train_block[L0_0_0]",
                                 "child:L0_1_0": "train_block[L0_1_0]"}}]


def test_a_two_level_child_comes_from_lod_distill():
    p = {"blocks": [{"id": "L0_0_0", "level": 0, "children": []}, {"id": "L1_0_0", "level": 1, "children": ["L0_0_0"]},
                    {"id": "L2_0_0", "level": 2, "children": ["L1_0_0"]}]}
    nodes = planmod.lod_nodes(p)
    assert [n["name"] for n in nodes] == ["lod_distill[L1_0_0]", "lod_distill[L2_0_0]"]  # level by level
    assert nodes[1]["inputs"]["child:L1_0_0"] == "lod_distill[L1_0_0]"


def test_one_block_scene_builds_no_level(one_block, tmp_path):
    part = one_block["part"]
    assert len(part.blocks) == 1 and len(part.levels) == 1
    assert planmod.coarse_blocks(part) == [] and planmod.lod_nodes(part) == []
    with pytest.raises(BadInput, match="without children"):
        ld.run(ld.Recipe(block="L0_0_0", **FAST), {"scene": one_block["scene"], "partition": one_block["partition"]},
               tmp_path / "o")


# ------------------------------------------------------------------------------ distillation


def test_frozen_teachers_receive_no_gradient(chain):
    r = parse(ld.Recipe, {"block": "L1_0_0", **FAST}, "lod")
    D = ld.Distiller(r, inputs_for(chain, "L1_0_0"), torch.device("cpu"), lambda s: None)
    D.build_pool()
    before = {tid: {k: v.clone() for k, v in m.state_dict().items()} for tid, m in D.teacher_models.items()}
    s0 = {k: v.clone() for k, v in D.student.state_dict().items()}
    for _ in range(2):
        st = D.train_step()
        assert math.isfinite(st["loss"]) and st["samples"] > 0 and "density" in st
    for tid, m in D.teacher_models.items():
        assert not m.training
        for n, p in m.named_parameters():
            assert not p.requires_grad and p.grad is None, f"teacher {tid} parameter {n} got a gradient"
        for k, v in m.state_dict().items():
            assert torch.equal(v, before[tid][k]), f"teacher {tid} {k} changed"
    # ... while the student learned
    assert any(p.grad is not None for p in D.student.parameters())
    assert any(not torch.equal(v, s0[k]) for k, v in D.student.state_dict().items())


def test_teacher_values_shift_density_into_the_coarse_frame(chain):
    r = parse(ld.Recipe, {"block": "L1_0_0", **FAST}, "lod")
    D = ld.Distiller(r, inputs_for(chain, "L1_0_0"), torch.device("cpu"), lambda s: None)
    b = D.block
    from citymath.contraction import contract

    world = np.array([[b.cell[0] + 0.3 * (b.cell[1] - b.cell[0]), 0.5 * (b.cell[2] + b.cell[3]), 2.0],
                      [b.cell[0] + 0.8 * (b.cell[1] - b.cell[0]), 0.5 * (b.cell[2] + b.cell[3]), 5.0]])
    pos = contract(torch.from_numpy((world - np.asarray(b.center)) * b.scale).float())
    vt, has = ld.teacher_values(D.teachers, pos, b.center, b.scale)
    assert has.all()
    for i, x in enumerate(world):
        tp = [t for t in D.teachers if (t.owned[0] is None or x[0] >= t.owned[0]) and
              (t.owned[1] is None or x[0] < t.owned[1])][0]
        with torch.no_grad():
            v = tp.model.field.values(contract(tp.to_local(torch.from_numpy(x[None]))))
        # same world density: sigma_coarse_local = sigma_child_local * scale_child / scale_coarse
        assert math.isclose(float(vt[i, 0]), float(v[0, 0]) + math.log(tp.scale / b.scale), rel_tol=0, abs_tol=1e-4)
        torch.testing.assert_close(vt[i, 1:], v[0, 1:])
    assert math.isclose(D.teachers[0].scale / b.scale, 2.0, rel_tol=0.05)  # same grid, half the resolution per metre


def test_run_writes_a_submodel_folder_that_loads(chain, tmp_path):
    out = tmp_path / "L1"
    m = ld.run(parse(ld.Recipe, {"block": "L1_0_0", **FAST}, "lod"), inputs_for(chain, "L1_0_0"), out,
               log=lambda s: None)
    assert sorted(p.name for p in out.iterdir()) == ["log.jsonl", "model.json", "model.safetensors"]
    sm = load_submodel(out)
    b = chain["part"].block("L1_0_0")
    assert sm.meta["block"] == "L1_0_0" and np.allclose(sm.meta["center"], b.center) and sm.meta["scale"] == b.scale
    mj = json.loads((out / "model.json").read_text())
    assert mj["stage"] == "lod_distill" and mj["level"] == 1 and mj["distilled_from"] == ["L0_0_0", "L0_1_0"]
    assert mj["field"]["grid_resolution"] == TINY_FIELD["grid_resolution"]  # same grid resolution as the children
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    evals = [x for x in lines if x.get("event") == "eval"]
    assert len(evals) == 2 and all("wall_s" in x and "psnr" in x and "children_psnr" in x for x in evals)
    assert "lod_psnr" in evals[-1] and "fidelity_psnr" in evals[-1]
    assert m["steps"] == 3 and m["block"] == "L1_0_0" and m["wall_s"] > 0
    # and it renders
    with torch.no_grad():
        o = torch.zeros(4, 3)
        o[:, 2] = 0.8
        d = torch.tensor([[0.0, 0.0, -1.0]]).expand(4, 3).contiguous()
        outr = sm.render_rays(o, d)
    assert torch.isfinite(outr["rgb"]).all()


def test_checkpoint_resume_and_refusal(chain, tmp_path):
    rec = parse(ld.Recipe, {"block": "L1_0_0", **{**FAST, "steps": 4, "ckpt_every": 2, "eval_lod": False}}, "lod")
    ck = FolderCheckpointer(tmp_path / "ck")
    ld.run(rec, inputs_for(chain, "L1_0_0"), tmp_path / "a", ck, log=lambda s: None)
    assert ck.latest() is not None and ck.latest().name == "step_00000002"
    m = ld.run(rec, inputs_for(chain, "L1_0_0"), tmp_path / "b", ck, log=lambda s: None)
    lines = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert any(x.get("event") == "resumed" and x["from_step"] == 2 for x in lines) and m["steps"] == 4
    other = parse(ld.Recipe, {"block": "L1_0_0", **{**FAST, "steps": 5, "ckpt_every": 2, "eval_lod": False}}, "lod")
    with pytest.raises(BadInput, match="another recipe"):
        ld.run(other, inputs_for(chain, "L1_0_0"), tmp_path / "c", ck, log=lambda s: None)


def test_bad_inputs(chain, tmp_path, capsys):
    with pytest.raises(BadInput, match="no submodel for child"):
        ld.run(ld.Recipe(block="L1_0_0", **FAST), {"scene": chain["scene"], "partition": chain["partition"]},
               tmp_path / "x")
    with pytest.raises(BadInput, match="not found"):
        ld.run(ld.Recipe(block="L9_0_0", **FAST), inputs_for(chain, "L1_0_0"), tmp_path / "y")
    wrong = inputs_for(chain, "L1_0_0")
    wrong["child:L0_0_0"] = chain["models"]["L0_1_0"]
    with pytest.raises(BadInput, match="expected 'L0_0_0'"):
        ld.run(ld.Recipe(block="L1_0_0", **FAST), wrong, tmp_path / "z")
    with pytest.raises(BadInput, match="steps"):
        parse(ld.Recipe, {"steps": 0}, "lod")
    assert ld.main(["--scene", str(chain["scene"]), "--partition", str(chain["partition"]), "--block", "L1_0_0",
                    "--out", str(tmp_path / "cli")]) == 2
    assert "no submodel for child" in capsys.readouterr().err
