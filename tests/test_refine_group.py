"""refine on a Ray Train group (issue 19): the split of the blocks, the exchange's exact backward,
and the whole stage on 2 CPU workers equal to one process (same seed, same steps) on a 2x2 city.
Tiny untrained submodels (test_lod_distill's)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from test_lod_distill import build_chain
from test_refine import inputs_of
from workers import group as grp
from workers import refine as rf
from workers.common import FolderCheckpointer, key_dict, parse
from workers.submodel import load_submodel, submodel_folder

RECIPE = dict(mlp_steps=3, mlp_pool=128, mlp_batch=64, steps=4, rays_per_batch=64, eval_max_views=1,
              eval_scale=0.5, ckpt_every=0, coarse_fraction=0.25)


def test_assign_balances_longest_first():
    assert grp.assign([5, 4, 3, 3, 1], 2) == [0, 1, 1, 0, 1]
    assert grp.assign([1, 1, 1], 1) == [0, 0, 0]
    owner = grp.assign([3.0, 0.5, 2.0, 2.0, 0.5, 1.0], 3)
    totals = [sum(x for x, w in zip([3.0, 0.5, 2.0, 2.0, 0.5, 1.0], owner) if w == r) for r in range(3)]
    assert max(totals) == 3.0  # the optimum
    assert grp.assign([1.0], 4) == [0]
    with pytest.raises(ValueError):
        grp.assign([1.0], 0)


def test_workers_is_not_part_of_the_key():
    one = parse(rf.Recipe, {"workers": 1}, "refine")
    two = parse(rf.Recipe, {"workers": 2}, "refine")
    assert key_dict(one) == key_dict(two) and "workers" not in key_dict(two)
    assert key_dict(parse(rf.Recipe, {"steps": 3}, "refine")) != key_dict(one)
    with pytest.raises(Exception, match="workers"):
        parse(rf.Recipe, {"workers": 0}, "refine")


def test_folder_checkpointer_steps_at_and_parts(tmp_path):
    ck = FolderCheckpointer(tmp_path / "ck", keep=2)
    src = tmp_path / "src"
    src.mkdir()
    (src / "x").write_text("1")
    for s in (1, 2, 3):
        ck.save(s, src)
    assert ck.steps() == [2, 3] and ck.at(2).name == "step_00000002" and ck.at(1) is None
    part = ck.part("worker-1-of-2")
    assert part.latest() is None and part.steps() == []
    part.save(5, src)
    assert part.steps() == [5] and ck.steps() == [2, 3]


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    torch.set_num_threads(1)
    return build_chain(tmp_path_factory.mktemp("groupcity"), (2, 2))


def test_block_loads_split_a_2x2_city(city):
    part = city["part"]
    loads = rf.block_loads(part, inputs_of(city))
    assert len(loads) == len(part.blocks) and all(x > 0 for x in loads)
    assert sum(loads) == pytest.approx(2.0)  # two shares: rays and bytes
    owner = grp.assign(loads, 2)
    assert set(owner) == {0, 1}


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.ray
def test_two_workers_equal_one_process(city, local_ray, tmp_path):
    """Same seed, same steps: the refined fields, the shared MLP and every metric equal the single
    process's up to float rounding; each worker wrote only its own blocks; rank 0 the shared files."""
    torch.set_num_threads(1)
    one = rf.run(parse(rf.Recipe, RECIPE, "refine"), inputs_of(city), tmp_path / "one", log=lambda s: None)
    two = rf.run(parse(rf.Recipe, {**RECIPE, "workers": 2}, "refine"), inputs_of(city), tmp_path / "two",
                 log=lambda s: None)
    assert two["workers"] == 2 and one["workers"] == 1
    assert sorted(sum(two["worker_blocks"], [])) == sorted(b.id for b in city["part"].blocks)
    assert all(two["worker_blocks"]) and two["exchange_mb_per_step"] > 0
    assert two["worker_peak_rss_gb"] > 0
    for tag in ("before", "mlp_only", "after"):
        for k, v in one[tag].items():
            if isinstance(v, float):
                assert two[tag][k] == pytest.approx(v, rel=1e-4, abs=1e-4), (tag, k)
    for b in city["part"].blocks:
        a = load_submodel(submodel_folder(tmp_path / "one", b.id), "cpu")
        c = load_submodel(submodel_folder(tmp_path / "two", b.id), "cpu")
        for (n, p), (_, q) in zip(a.field.named_parameters(), c.field.named_parameters()):
            assert torch.allclose(p, q, rtol=1e-4, atol=1e-6), (b.id, n, float((p - q).abs().max()))
        for p, q in zip(a.deferred.parameters(), c.deferred.parameters()):
            assert torch.allclose(p, q, rtol=1e-4, atol=1e-6), b.id
    assert json.loads((tmp_path / "two" / "modelset.json").read_text()) == \
        json.loads((tmp_path / "one" / "modelset.json").read_text())
    mlp1, mlp2 = (json.loads((tmp_path / d / "deferred_mlp.json").read_text()) for d in ("one", "two"))
    assert mlp1.keys() == mlp2.keys()
    for k, v in mlp1.items():
        if k.endswith(("_weights", "_bias")):
            assert np.allclose(mlp2[k], v, rtol=1e-4, atol=1e-6), k
        else:
            assert mlp2[k] == v, k
    lines = [json.loads(x) for x in (tmp_path / "two" / "log.jsonl").read_text().splitlines()]
    assert [x["tag"] for x in lines if x.get("event") == "eval"] == ["before", "mlp_only", "after"]
    assert lines[0]["workers"] == 2


@pytest.mark.ray
def test_group_resumes_from_the_step_every_worker_saved(city, local_ray, tmp_path):
    """Worker checkpoints are kept apart (``part``); a group restarted with one worker a
    checkpoint behind resumes from the newest step both saved, and ends where an uninterrupted
    group does."""
    torch.set_num_threads(1)
    rec = parse(rf.Recipe, {**RECIPE, "steps": 5, "ckpt_every": 2, "eval_lod": False, "workers": 2}, "refine")
    ck = FolderCheckpointer(tmp_path / "ck")
    full = rf.run(rec, inputs_of(city), tmp_path / "a", ck, log=lambda s: None)
    w0, w1 = ck.part("worker-0-of-2"), ck.part("worker-1-of-2")
    assert w0.steps() == [2, 4] and w1.steps() == [2, 4] and ck.steps() == []
    # worker 1 lost its newest checkpoint (it died while saving step 4)
    import shutil

    shutil.rmtree(w1.at(4))
    again = rf.run(rec, inputs_of(city), tmp_path / "b", ck, log=lambda s: None)
    lines = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert any(x.get("event") == "resumed" and x["from_step"] == 2 for x in lines)
    assert again["steps"] == 5
    assert again["after"]["l0_psnr"] == pytest.approx(full["after"]["l0_psnr"], abs=1e-4)
