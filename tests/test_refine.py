"""refine: the planner's decision (one block: no joint stage), the model-set layout (every block a
loadable submodel carrying the shared MLP, deferred_mlp.json in MERF's layout), metrics before and
after with the seam error, checkpoints, bad input. Tiny untrained submodels (test_lod_distill's)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from orchestrator import plan as planmod
from test_lod_distill import build_chain
from workers import refine as rf
from workers.common import BadInput, FolderCheckpointer, parse
from workers.submodel import load_submodel, submodel_folder

FAST = dict(mlp_steps=3, mlp_pool=128, mlp_batch=64, steps=2, rays_per_batch=64, eval_max_views=1, eval_scale=0.5,
            ckpt_every=0)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    torch.set_num_threads(1)
    return build_chain(tmp_path_factory.mktemp("refchain"), (2, 1))


@pytest.fixture(scope="module")
def one_block(tmp_path_factory):
    torch.set_num_threads(1)
    return build_chain(tmp_path_factory.mktemp("refone"), None)


def inputs_of(chain) -> dict:
    return {"scene": chain["scene"], "partition": chain["partition"],
            **{f"model:{b}": f for b, f in chain["models"].items()}}


@pytest.fixture(scope="module")
def refined(chain, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("refined") / "set"
    m = rf.run(parse(rf.Recipe, FAST, "refine"), inputs_of(chain), out, log=lambda s: None)
    return out, m


# ----------------------------------------------------------------------------------- the planner


def test_one_block_scene_runs_no_joint_stage(one_block, tmp_path):
    part = one_block["part"]
    ok, why = planmod.needs_refine(part)
    assert not ok and "one block" in why
    assert planmod.needs_refine(one_block["partition"]) == (ok, why)  # folder and dict forms agree
    assert planmod.needs_refine(json.loads((one_block["partition"] / "partition.json").read_text())) == (ok, why)
    assert planmod.coarse_blocks(part) == []
    with pytest.raises(BadInput, match="refine is not needed"):
        rf.run(parse(rf.Recipe, FAST, "refine"), inputs_of(one_block), tmp_path / "o", log=lambda s: None)
    # the one block's train_block folder is what bake uses
    assert submodel_folder(one_block["models"]["L0_0_0"], "L0_0_0") == one_block["models"]["L0_0_0"]


def test_needs_refine_and_inputs(chain):
    ok, why = planmod.needs_refine(chain["part"])
    assert ok and "2 level-0 blocks" in why
    assert not planmod.needs_refine({"blocks": [{"id": "L0_0_0", "level": 0}, {"id": "L1_0_0", "level": 1}]})[0]
    assert planmod.refine_inputs(chain["part"]) == {"scene": "ingest", "partition": "partition",
                                                    "model:L0_0_0": "train_block[L0_0_0]",
                                                    "model:L0_1_0": "train_block[L0_1_0]",
                                                    "model:L1_0_0": "lod_distill[L1_0_0]"}


def test_submodel_folder(refined, chain, tmp_path):
    out, _ = refined
    assert submodel_folder(out, "L0_1_0") == out / "blocks" / "L0_1_0"
    with pytest.raises(BadInput, match="no block 'L7_0_0'"):
        submodel_folder(out, "L7_0_0")
    with pytest.raises(BadInput, match="name the block"):
        submodel_folder(out)
    with pytest.raises(BadInput, match="expected 'L0_1_0'"):
        submodel_folder(chain["models"]["L0_0_0"], "L0_1_0")
    with pytest.raises(BadInput, match="neither a submodel folder"):
        submodel_folder(tmp_path)


# ------------------------------------------------------------------------------------ the stage


def test_model_set_layout_and_shared_mlp(refined, chain):
    from safetensors.torch import load_file

    out, _ = refined
    assert sorted(p.name for p in out.iterdir()) == ["blocks", "deferred_mlp.json", "deferred_mlp.safetensors",
                                                    "log.jsonl", "modelset.json"]
    mlp = load_file(str(out / "deferred_mlp.safetensors"))
    dj = json.loads((out / "deferred_mlp.json").read_text())
    assert {"0_weights", "1_weights", "2_weights", "0_bias", "1_bias", "2_bias"} <= set(dj)
    assert np.allclose(np.asarray(dj["0_weights"]), mlp["layers.0.weight"].double().numpy().T)
    for b in chain["part"].blocks:
        folder = out / "blocks" / b.id
        assert sorted(p.name for p in folder.iterdir()) == ["log.jsonl", "model.json", "model.safetensors"]
        m = load_submodel(folder)
        assert m.meta["block"] == b.id and np.allclose(m.meta["center"], b.center)
        for k, v in m.deferred.state_dict().items():
            assert torch.equal(v, mlp[k]), f"{b.id}: deferred {k} is not the shared MLP's"
        mj = json.loads((folder / "model.json").read_text())
        assert mj["stage"] == "refine" and mj["deferred_mlp"]["shared"] is True and mj["level"] == b.level


def test_the_shared_mlp_is_wider_and_starts_as_the_largest_blocks(refined, chain):
    from citymath.deferred_mlp import DeferredMLP

    out, _ = refined
    width = rf.Recipe().mlp_hidden
    dj = json.loads((out / "deferred_mlp.json").read_text())
    assert dj["hidden"] == [width, width] and width > 16
    for b in chain["part"].blocks:
        m = load_submodel(out / "blocks" / b.id)
        assert m.cfg.deferred_hidden == width and m.deferred.layers[0].out_features == width
    torch.manual_seed(3)
    narrow, wide = DeferredMLP(16, 2), DeferredMLP(width, 2)
    for p in narrow.parameters():
        p.data.normal_(0, 0.5)
    rf.embed_mlp(wide, narrow)
    x = torch.rand(257, 3), torch.rand(257, 4), torch.nn.functional.normalize(torch.randn(257, 3), dim=-1)
    assert torch.allclose(wide(*x), narrow(*x), atol=1e-6)
    with pytest.raises(ValueError, match="layers"):
        rf.embed_mlp(DeferredMLP(width, 3), narrow)


def test_phase1_distils_the_mixture(chain):
    """With the mixture as phase 1's target, the shared MLP moves toward the blocks' own MLPs
    blended by their weights: its error against that mixture falls."""
    r = parse(rf.Recipe, {**FAST, "mlp_steps": 60, "mlp_pool": 512, "mlp_batch": 256, "mlp_init": "fresh"}, "refine")
    R = rf.Refiner(r, inputs_of(chain), torch.device("cpu"), lambda s: None)
    R.set_trainable(False)
    pool = R.blend_pool()[0]
    idx = torch.arange(pool["rgb"].shape[0])
    rgb_d = pool["diffuse"] + (1 - pool["opacity"])[:, None]

    def err() -> float:
        with torch.no_grad():
            pred = rgb_d + R.mlp(rgb_d, pool["features"], pool["d"])
            return float((pred - R.mixture_target(0, pool, idx, rgb_d)).abs().mean())

    e0 = err()
    R.phase1(lambda obj: None)
    assert err() < 0.5 * e0


def test_metrics_before_and_after(refined):
    out, m = refined
    for tag in ("before", "mlp_only", "after"):
        ev = m[tag]
        assert ev["l0_views"] == 1 and ev["l0_psnr"] is not None and ev["l0_seam_pixels"] > 0
        assert {"l0_ssim", "l0_seam_psnr", "l0_nonseam_psnr", "lod1_psnr", "lod1_fine_psnr", "lod1_gap_db"} <= set(ev)
    assert m["psnr_before"] == m["before"]["l0_psnr"] and m["seam_psnr_after"] == m["after"]["l0_seam_psnr"]
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    evals = [x for x in lines if x.get("event") == "eval"]
    assert [x["tag"] for x in evals] == ["before", "mlp_only", "after"]
    assert all("wall_s" in x for x in lines) and evals[-1]["wall_s"] >= evals[0]["wall_s"]


def test_joint_phase_trains_fields_and_mlp(chain, tmp_path):
    r = parse(rf.Recipe, FAST, "refine")
    R = rf.Refiner(r, inputs_of(chain), torch.device("cpu"), lambda s: None)
    f0 = {k: v.clone() for k, v in R.field_params.items()}
    m0 = {k: v.clone() for k, v in R.mlp_params.items()}
    R.set_trainable(False)
    R.phase1(lambda obj: None)
    assert all(torch.equal(v, f0[k]) for k, v in R.field_params.items())  # phase 1: submodels frozen
    assert any(not torch.equal(v, m0[k]) for k, v in R.mlp_params.items())
    R.set_trainable(True)
    opt = R.make_opt()
    for s in (1, 2, 3, 4):
        R.train_step(opt, s)
    assert any(not torch.equal(v, f0[k]) for k, v in R.field_params.items())
    assert [R.level_of_step(s) for s in range(1, 9)] == [0, 0, 0, 1, 0, 0, 0, 1]  # coarse_fraction 0.25


def test_checkpoint_resume(chain, tmp_path):
    rec = parse(rf.Recipe, {**FAST, "steps": 3, "ckpt_every": 2, "eval_lod": False}, "refine")
    ck = FolderCheckpointer(tmp_path / "ck")
    rf.run(rec, inputs_of(chain), tmp_path / "a", ck, log=lambda s: None)
    assert ck.latest().name == "step_00000002"
    m = rf.run(rec, inputs_of(chain), tmp_path / "b", ck, log=lambda s: None)
    lines = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert any(x.get("event") == "resumed" and x["from_step"] == 2 for x in lines) and m["steps"] == 3
    assert [x["tag"] for x in lines if x.get("event") == "eval"] == ["before", "mlp_only", "after"]


def test_bad_inputs(chain, tmp_path, capsys):
    inp = inputs_of(chain)
    del inp["model:L1_0_0"]
    with pytest.raises(BadInput, match="no submodel for block"):
        rf.run(parse(rf.Recipe, FAST, "refine"), inp, tmp_path / "x", log=lambda s: None)
    inp = inputs_of(chain)
    inp["model:L0_0_0"] = chain["models"]["L0_1_0"]
    with pytest.raises(BadInput, match="expected 'L0_0_0'"):
        rf.run(parse(rf.Recipe, FAST, "refine"), inp, tmp_path / "y", log=lambda s: None)
    with pytest.raises(BadInput, match="coarse_fraction"):
        parse(rf.Recipe, {"coarse_fraction": 1.5}, "refine")
    assert rf.main(["--scene", str(chain["scene"]), "--partition", str(chain["partition"]), "--out",
                    str(tmp_path / "cli")]) == 2
    assert "no submodel for block" in capsys.readouterr().err


@pytest.mark.parametrize("damage, needle", [
    ("truncated", "{id}.npz: cannot read the block's pixel masks"),
    ("missing camera", "{id}.npz: no mask 'cam_{k}' for camera "),
    ("bad shape", r"{id}.npz:cam_{k}: pixel runs: expected an \(n, 3\) integer array"),
    ("outside", r"{id}.npz:cam_{k}: pixel runs outside the \d+x\d+ image"),
])
def test_a_damaged_mask_is_one_bad_input_naming_the_file(chain, tmp_path, damage, needle):
    """One failure policy for the partition's masks (workers.rays.BlockMasks), in every training stage."""
    from workers import lod_distill as ld

    part = tmp_path / "part"
    shutil.copytree(chain["partition"], part)
    fine, coarse = chain["part"].block("L0_0_0"), chain["part"].block("L1_0_0")
    for b in (fine, coarse):
        path = part / "masks" / f"{b.id}.npz"
        if damage == "truncated":
            path.write_bytes(path.read_bytes()[:40])
            continue
        with np.load(path) as z:
            masks = {k: z[k] for k in z.files}
        key = f"cam_{b.cameras[0]}"
        if damage == "missing camera":
            del masks[key]
        elif damage == "bad shape":
            masks[key] = masks[key][:, :2]
        else:
            masks[key] = masks[key] + np.array([0, 0, 100_000], dtype=masks[key].dtype)
        np.savez(path, **masks)
    with pytest.raises(BadInput, match=needle.format(id=fine.id, k=fine.cameras[0])):
        rf.run(parse(rf.Recipe, FAST, "refine"), {**inputs_of(chain), "partition": part}, tmp_path / "r",
               log=lambda s: None)
    with pytest.raises(BadInput, match=needle.format(id=coarse.id, k=coarse.cameras[0])):
        ld.run(ld.Recipe(block=coarse.id, steps=1), {"scene": chain["scene"], "partition": part,
                                                     **{f"child:{c}": chain["models"][c] for c in coarse.children}},
               tmp_path / "l", log=lambda s: None)


# ------------------------------------------------------------------- a visit back (docs/design.md §2.7)


def test_frozen_blocks_come_out_as_the_earlier_refinement_had_them(refined, chain, tmp_path):
    """Input earlier (a model set) and frozen: those blocks' weights and the shared MLP stay the
    earlier ones byte for byte, so their bakes are the same bytes; the other block trains."""
    from workers import bake

    earlier, _ = refined
    ids = sorted(chain["models"])
    changed = "L0_1_0"
    frozen = tuple(b for b in ids if b != changed)
    ins = {**inputs_of(chain), "earlier": earlier}
    rec = parse(rf.Recipe, {**FAST, "frozen": list(frozen)}, "refine")
    m = rf.run(rec, ins, tmp_path / "back", log=lambda s: None)
    assert m["mlp_only"] is None  # no phase 1: the MLP is the earlier one
    weights = lambda root, b: (root / "blocks" / b / "model.safetensors").read_bytes()  # noqa: E731
    for b in frozen:
        assert weights(tmp_path / "back", b) == weights(earlier, b)
    assert (tmp_path / "back" / "deferred_mlp.safetensors").read_bytes() == (earlier / "deferred_mlp.safetensors").read_bytes()
    a = load_submodel(tmp_path / "back" / "blocks" / changed).field.state_dict()
    src = load_submodel(submodel_folder(chain["models"][changed], changed)).field.state_dict()
    assert any(not torch.equal(a[k], src[k]) for k in a)  # trained from its input, not frozen
    small = parse(bake.Recipe, {"sparse_grid_resolution": 32, "triplane_resolution": 64, "eval_max_views": 0,
                                "min_psnr": 0.0}, "bake")
    digests = []
    for root in (earlier, tmp_path / "back"):
        out = tmp_path / f"bake-{len(digests)}"
        bake.run(small, {"scene": chain["scene"], "partition": chain["partition"],
                         "submodel": root / "blocks" / frozen[0]}, out)
        digests.append({p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()})
    assert digests[0] == digests[1]
    with pytest.raises(BadInput, match="input earlier, which is missing"):
        rf.run(rec, inputs_of(chain), tmp_path / "none", log=lambda s: None)
    with pytest.raises(BadInput, match="frozen: L9_9_9 not blocks"):
        rf.run(parse(rf.Recipe, {**FAST, "frozen": ["L9_9_9"]}, "refine"), ins, tmp_path / "bad", log=lambda s: None)
    shutil.copytree(earlier, tmp_path / "no_mlp")
    (tmp_path / "no_mlp" / "deferred_mlp.safetensors").unlink()
    with pytest.raises(BadInput, match="deferred_mlp.safetensors: not this refinement's MLP"):
        rf.run(rec, {**ins, "earlier": tmp_path / "no_mlp"}, tmp_path / "nomlp", log=lambda s: None)
    with pytest.raises(BadInput, match="nothing to train"):
        rf.run(parse(rf.Recipe, {**FAST, "frozen": ids}, "refine"), ins, tmp_path / "all", log=lambda s: None)
