"""What an operator sees while a run runs (orchestrator.monitor's live view, workers.submodel's
progress lines), without a cluster: fake clocks, fake drivers, a run record."""

import io
import re
from types import SimpleNamespace

import pytest
import yaml

from orchestrator import config, costmodel, monitor
from orchestrator.config import Resources
from orchestrator.dag import State
from workers.common import BadInput, apply_sets, metrics_line, num
from workers.submodel import Heartbeat

CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # anything but tab and newline


class Clock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def test_heartbeat_writes_at_most_one_line_per_interval_with_rates_and_eta():
    clock, lines = Clock(), []
    beat = Heartbeat(lines.append, steps=600, rays_per_step=2048, every_s=5.0, clock=clock)
    for step in range(1, 100):  # 99 steps in 4.95 s: no line yet
        clock.t = step * 0.05
        beat(step)
    assert lines == []
    clock.t = 5.0
    beat(100)
    clock.t = 10.0
    beat(150)  # the docstring's example: 50 steps in 5 s
    assert [x["step"] for x in lines] == [100, 150]
    assert lines[1] == {"event": "progress", "step": 150, "steps": 600, "steps_per_s": 10.0,
                        "rays_per_s": 20480.0, "eta_s": 45.0}
    clock.t = 20.0
    beat(150)  # a loop that did not move writes nothing (no division by zero)
    assert len(lines) == 2


def test_heartbeat_interval_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("CITYWEB_PROGRESS_S", "0.25")
    assert Heartbeat(print, 10, 1).every_s == 0.25


def test_latest_keeps_the_live_fields_and_refines_psnr_name():
    rec = {"event": "progress", "step": 150, "steps": 600, "rays_per_s": 20480.0, "eta_s": 45.0, "wall_s": 12.5,
           "block": "L0_0_0", "flag": True}
    assert monitor.latest(rec) == {"step": 150.0, "steps": 600.0, "rays_per_s": 20480.0, "eta_s": 45.0,
                                   "wall_s": 12.5}
    assert monitor.latest({"event": "eval", "phase": 2, "step": 30, "l0_psnr": 22.25})["psnr"] == 22.25
    assert monitor.latest({"psnr": 20.0, "l0_psnr": 19.0})["psnr"] == 20.0


def test_activity_says_waiting_until_the_task_starts_then_its_progress():
    assert monitor.needs(Resources(num_cpus=1)) == "1 CPU"
    assert monitor.needs(Resources(num_cpus=2, num_gpus=1, memory_gb=8)) == "2 CPU, 1 GPU, 8 GiB"
    assert monitor.needs(Resources(num_cpus=1), workers=2) == "2 x 1 CPU"  # a refine group
    assert monitor.activity("running", {}, "1 CPU") == "waiting (needs 1 CPU)"
    live = {"started": 100.0, "step": 120, "steps": 600, "rays_per_s": 8800.4, "psnr": 21.3449, "eta_s": 380.06}
    assert monitor.activity("running", live, "1 CPU", now=195.2) == (
        "step 120/600 (20%), 8800 rays/s, psnr 21.34 dB, elapsed 95.2 s, eta 380.1 s")
    assert monitor.activity("running", {"started": 0.0, "phase": 2, "step": 3, "steps": 600}, now=1200.0) == (
        "phase 2 step 3/600 (0%), elapsed 20.0 min")
    assert monitor.activity("running", {"started": 0.0}, now=3.0) == "running, elapsed 3.0 s"
    assert monitor.activity("done", live) == "done"


def _driver(runs):
    return SimpleNamespace(runs=runs)


def _run(name, state, live=None, error=None):
    node = SimpleNamespace(name=name, resources=Resources(num_cpus=1))
    return SimpleNamespace(node=node, state=state, live=live or {}, error=error)


def test_progress_without_a_terminal_prints_plain_throttled_lines():
    out, clock = io.StringIO(), Clock(1000.0)
    view = monitor.Progress(out, tty=False, every_s=30.0, clock=clock)
    a, b = _run("train_block[L0_0_0]", State.RUNNING), _run("train_block[L0_1_0]", State.RUNNING)
    runs = {"ingest": _run("ingest", State.DONE), a.node.name: a, b.node.name: b}
    view(_driver(runs))
    a.live = {"started": 1001.0}
    for t in range(1002, 1070, 2):  # the node reports every 2 s; a line at most every 30 s
        clock.t = float(t)
        a.live = {"started": 1001.0, "step": t - 1001, "steps": 100, "rays_per_s": 5000.0, "eta_s": 10.0}
        view(_driver(runs))
    a.state = State.DONE
    view(_driver(runs))
    text = out.getvalue()
    assert not CONTROL.search(text)
    lines = text.splitlines()
    assert any(line.endswith("train_block[L0_1_0]: waiting (needs 1 CPU)") for line in lines)
    assert any(line.endswith("train_block[L0_0_0]: running") for line in lines)
    steps = [int(m.group(1)) for m in re.finditer(r"train_block\[L0_0_0\]: step (\d+)/100", text)]
    assert steps == [1, 31, 61]  # first as soon as there is progress, then every 30 s
    assert lines[-1].endswith("3/3 train_block[L0_0_0]: done") or lines[-1].endswith("2/3 train_block[L0_0_0]: done")


def test_progress_on_a_terminal_redraws_a_bar_per_running_node():
    out, clock = io.StringIO(), Clock(0.0)
    view = monitor.Progress(out, tty=True, clock=clock)
    a = _run("refine", State.RUNNING, {"started": 0.0, "step": 50, "steps": 200, "psnr": 20.5})
    view(_driver({"refine": a}))
    clock.t = 5.0
    a.live = {**a.live, "step": 100}
    view(_driver({"refine": a}))
    assert "\r" in out.getvalue() and "step 100/200 (50%)" in out.getvalue()
    assert "refine" in view.bars
    a.state = State.DONE
    view(_driver({"refine": a}))
    assert view.bars == {} and "refine: done" in out.getvalue()


def test_live_view_from_the_run_record_prefers_the_fresher_live_values():
    rec = {"run_id": "toy-1", "state": "running", "nodes": {
        "ingest": {"state": "done"},
        "train_block[L0_0_0]": {"state": "running", "needs": "1 CPU", "live": {"started": 0.0, "step": 10, "steps": 50}},
        "train_block[L0_1_0]": {"state": "running", "needs": "1 CPU"}}}
    text = monitor.live_view(rec, {"train_block[L0_0_0]": {"started": 0.0, "step": 20, "steps": 50}}, now=30.0)
    assert text.splitlines() == ["toy-1: running; 1 done, 2 running",
                                 "  train_block[L0_0_0]: step 20/50 (40%), elapsed 30.0 s",
                                 "  train_block[L0_1_0]: waiting (needs 1 CPU)"]


def test_console_numbers_are_rounded_by_what_they_are():
    assert num(18.993123036875023) == "18.99" and num(None) == "n/a" and num(0.77741, 3) == "0.777"
    line = metrics_line({"l0_psnr": 20.588370872678112, "lod1_gap_db": 0.5612, "l0_ssim": 0.71234,
                         "train_s": 12.345, "l0_seam_mse": 0.0365512, "views": 6, "lpips": None,
                         "lod_views": {"1": 2}, "ok": True})
    assert line == "l0_psnr 20.59, lod1_gap_db 0.56, l0_ssim 0.712, train_s 12.3, l0_seam_mse 0.03655, views 6, lpips n/a"


def test_set_overrides_dotted_keys_and_fails_clearly(tmp_path):
    assert apply_sets({"train": {"steps": 900}}, ["train.steps=50", "refine.steps=[1]"]) == {
        "train": {"steps": 50}, "refine": {"steps": [1]}}
    with pytest.raises(BadInput, match=r"--set steps: expected KEY=VALUE"):
        apply_sets({}, ["steps"])
    with pytest.raises(BadInput, match=r"--set train.steps.x=1: steps is not a mapping"):
        apply_sets({"train": {"steps": 5}}, ["train.steps.x=1"])
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"name": "c", "source": {"kind": "synth"}, "train": {"steps": 900}}))
    cfg, _ = config.load(path, sets=["train.steps=50", "train.eval_every=25"])
    assert (cfg.train.steps, cfg.train.eval_every) == (50, 25)
    assert config.load(path)[0].train.steps == 900  # the file is untouched
    with pytest.raises(BadInput, match=r"c.yaml: .*train.*stepz"):
        config.load(path, sets=["train.stepz=5"])
    with pytest.raises(BadInput, match=r"train.steps: expected"):
        config.load(path, sets=["train.steps=ten"])


def test_set_keys_the_nodes_it_changes(tmp_path):
    from orchestrator.dag import node_key

    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"name": "c", "source": {"kind": "synth"}}))

    def keys(sets):
        cfg, base = config.load(path, sets=sets)
        blocks, _ = costmodel.blocks_from_grid(cfg, costmodel.capture_for(cfg))
        nodes = {n.stage: n for n in costmodel.graph_nodes(cfg, blocks, base).nodes}
        return {st: node_key(nodes[st], {k: "d" * 64 for k in nodes[st].inputs}) for st in ("synth", "train_block")}

    plain, steps, cpus = keys([]), keys(["train.steps=50"]), keys(["resources.train_block.num_cpus=2"])
    assert steps["train_block"] != plain["train_block"] and steps["synth"] == plain["synth"]
    assert cpus == plain  # resources are never part of a key


def test_remaining_drops_the_cached_nodes_and_their_edges():
    t = costmodel.Task
    pred = SimpleNamespace(tasks=[t("a", "x", 10.0, 1.0), t("b", "x", 20.0, 1.0, ("a",)),
                                  t("c", "x", 5.0, 1.0, ("a",)), t("d", "x", 1.0, 1.0, ("b", "c"))])
    assert costmodel.remaining(pred, set(), 1) == (36.0, 4)
    assert costmodel.remaining(pred, {"a"}, 2) == (21.0, 3)
    assert costmodel.remaining(pred, {"a", "b", "c", "d"}, 2) == (0.0, 0)


def test_checkpoint_shards_hold_one_part_of_the_state_each_and_restore_exactly(tmp_path):
    """Parameters with their Adam moments go to shards of about ``shard_bytes`` (what bounds the
    host memory of refine's checkpoint), and a resume restores parameters and moments exactly."""
    import torch

    from workers.common import FolderCheckpointer
    from workers.submodel import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    params = {f"block{i}.w": torch.nn.Parameter(torch.randn(1000)) for i in range(5)}  # 4 kB each
    opt = torch.optim.Adam(list(params.values()), lr=0.1)
    sum((p ** 2).sum() for p in params.values()).backward()
    opt.step()
    ck = FolderCheckpointer(tmp_path / "ckpt")
    meta = {"format": "t/1", "recipe_sha256": "abc", "step": 1}
    save_checkpoint(ck, 1, params, [opt], {"rng": torch.arange(3)}, meta, [{"step": 1}], "t_", shard_bytes=20_000)
    from safetensors import safe_open

    shards = sorted(ck.latest().glob("state-*.safetensors"))
    per_shard = []
    for path in shards:
        with safe_open(str(path), framework="pt") as f:
            per_shard.append(sum(k.startswith("param.") for k in f.keys()))
    assert per_shard == [2, 2, 1]  # 12 kB a parameter with its moments: a shard closes past 20 kB
    fresh = {k: torch.nn.Parameter(torch.zeros_like(v)) for k, v in params.items()}
    opt2 = torch.optim.Adam(list(fresh.values()), lr=0.1)
    got, extra, lines = load_checkpoint(ck.latest(), fresh, [opt2], "t/1", "abc")
    assert got["shards"] == 3 and torch.equal(extra["rng"], torch.arange(3)) and lines == [{"step": 1}]
    for k in params:
        assert torch.equal(fresh[k], params[k])
        a, b = opt.state[params[k]], opt2.state[fresh[k]]
        assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    (ck.latest() / "state-00002.safetensors").unlink()  # a lost shard is a clear error, not a silent restart
    with pytest.raises(BadInput, match=r"state-00002.safetensors: checkpoint shard missing"):
        load_checkpoint(ck.latest(), fresh, [opt2], "t/1", "abc")


def test_the_cost_model_knows_the_checkpoint_shard_size():
    from workers.submodel import CKPT_SHARD_BYTES

    assert costmodel.CKPT_SHARD_BYTES == CKPT_SHARD_BYTES
