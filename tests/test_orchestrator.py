"""The control plane on real stages: cache keys, cache hits, reruns, and the CLI's errors."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator import config, plan as planmod
from orchestrator.dag import Driver, State
from orchestrator.store import Store

TINY = Path(__file__).parent / "configs" / "tiny.yaml"


def tiny_config(tmp_path, **overrides):
    data = yaml.safe_load(TINY.read_text())
    data["store"]["url"] = str(tmp_path / "store")
    for section, values in overrides.items():
        if isinstance(values, dict):
            data.setdefault(section, {}).update(values)
        else:
            data[section] = values
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run_inline(cfg_path, run_id):
    cfg, base = config.load(cfg_path)
    store = Store(cfg.store.url)
    plan = planmod.build(cfg, base)
    store.begin_run(run_id, {"config": str(cfg_path), "name": cfg.name})  # as ``run`` records it
    driver = Driver(plan, store, lambda node, folder: planmod.expand(cfg, plan, node, folder),
                    run_id, use_ray=False)
    runs = driver.run()
    store.finish_run(run_id, "succeeded")
    return runs, store


def counts(runs):
    return {s: sum(r.state is s for r in runs.values()) for s in (State.DONE, State.CACHED,
                                                                  State.FAILED)}


def computed(runs):
    return {n for n, r in runs.items() if r.state is State.DONE}


@pytest.mark.slow
def test_rerun_hits_cache_and_recipe_change_recomputes_only_dependents(tmp_path, capsys):
    path = tiny_config(tmp_path)
    first, store = run_inline(path, "r1")
    assert set(first) == {"synth", "ingest", "partition", "gather[L0_0_0]", "gather[L0_1_0]",
                          "train_block[L0_0_0]", "train_block[L0_1_0]", "refine", "bake[L0_0_0]",
                          "bake[L0_1_0]", "package"}
    assert counts(first) == {State.DONE: 11, State.CACHED: 0, State.FAILED: 0}
    # every computed node records when its task body ran: the report's timeline is measured
    from orchestrator import report

    rec = next(r for r in store.list_runs() if r["run_id"] == "r1")
    assert all(n["started"] <= n["ended"] for n in rec["nodes"].values())
    sched = report.schedule(rec["nodes"], rec["created"])
    assert all(v["measured"] for v in sched.values())
    assert sched["package"]["start"] >= max(sched[b]["end"] for b in ("bake[L0_0_0]", "bake[L0_1_0]"))
    # the training nodes' final published metrics stay in the run record (docs/metrics.md)
    logs = {b: [json.loads(x) for x in (store.materialize(first[b].digest) / "log.jsonl")
                .read_text().splitlines()] for b in ("train_block[L0_0_0]", "train_block[L0_1_0]")}
    for b, lines in logs.items():
        last_eval = [x for x in lines if "psnr" in x][-1]
        assert rec["nodes"][b]["live"]["psnr"] == pytest.approx(last_eval["psnr"])
        assert rec["nodes"][b]["live"]["step"] == max(x["step"] for x in lines if "step" in x)
    assert not store.live("r1")  # the run ended: nothing left in live/
    # every computed node records its peak memory; a cache hit keeps the computation's
    assert all(r.usage["peak_rss_gb"] > 0.05 for r in first.values())
    second, _ = run_inline(path, "r2")
    assert counts(second) == {State.DONE: 0, State.CACHED: 11, State.FAILED: 0}
    assert {n: r.usage for n, r in second.items()} == {n: r.usage for n, r in first.items()}
    rec2 = next(r for r in store.list_runs() if r["run_id"] == "r2")
    assert rec2["nodes"]["refine"]["usage"] == first["refine"].usage
    # status shows the newest run node by node: measured peak RSS beside the cost model's prediction
    from orchestrator import cli

    capsys.readouterr()
    assert cli.main(["status", str(path)]) == 0
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("train_block[")}
    assert set(rows) == {"train_block[L0_0_0]", "train_block[L0_1_0]"}
    for name, cols in rows.items():
        assert cols[1] == "cached" and float(cols[3]) >= 0 and float(cols[5]) > 0  # pred_s, pred_gb: numbers, not "-"
        assert float(cols[4]) == pytest.approx(first[name].usage["peak_rss_gb"], abs=0.005 + 1e-9)  # peak_gb, printed to 0.01
    # A bake setting reruns the bakes; the package reruns only if a baked artifact changed
    # (content addressing cuts off downstream work when a new recipe gives the same bytes).
    path = tiny_config(tmp_path, bake={"alpha_threshold": 0.02, "plane_dilation": 3})
    third, _ = run_inline(path, "r3")
    changed = any(third[b].digest != second[b].digest for b in ("bake[L0_0_0]", "bake[L0_1_0]"))
    assert changed
    assert computed(third) == {"bake[L0_0_0]", "bake[L0_1_0]", "package"}
    # A training setting reruns everything downstream of the blocks' data; the prefix and the
    # gathered data (which the steps do not decide) stay cached.
    path = tiny_config(tmp_path, bake={"alpha_threshold": 0.02, "plane_dilation": 3},
                       train={"steps": 13})
    fifth, _ = run_inline(path, "r5")
    assert {n for n, r in fifth.items() if r.state is State.CACHED} == {"synth", "ingest", "partition",
                                                                        "gather[L0_0_0]", "gather[L0_1_0]"}
    # Resources never enter a key.
    path = tiny_config(tmp_path, bake={"alpha_threshold": 0.02, "plane_dilation": 3},
                       train={"steps": 13},
                       resources={"train_block": {"num_cpus": 2, "max_retries": 5}})
    fourth, _ = run_inline(path, "r4")
    assert counts(fourth)[State.DONE] == 0
    assert store.verify().ok


def test_cache_key_ignores_resources_and_tracks_recipe(tmp_path):
    cfg, base = config.load(tiny_config(tmp_path))
    plan = planmod.build(cfg, base)
    node = plan.node("partition")
    from orchestrator.dag import node_key

    key = node_key(node, {"scene": "d" * 64})
    other = dataclasses.replace(node, resources=dataclasses.replace(node.resources, num_cpus=8))
    assert node_key(other, {"scene": "d" * 64}) == key
    changed = dataclasses.replace(node, recipe=dataclasses.replace(node.recipe, margin=0.2))
    assert node_key(changed, {"scene": "d" * 64}) != key
    assert node_key(node, {"scene": "e" * 64}) != key


@pytest.mark.parametrize("text, message", [
    ("bogus: 1\n", "bogus: unknown key"),
    ("train:\n  steps: ten\n", "train.steps: expected an integer, got 'ten'"),
    ("partition:\n  grid: [2]\n", "partition.grid"),
    ("source:\n  kind: colmap\n", "source: path: required"),
    ("train:\n  pixel_cache_mb: 0.005\n", "train: pixel_cache_mb: 0.005 MB holds 714 training pixels, fewer than one batch"),
    ("refine:\n  pixel_cache_mb: 0\n", "refine: pixel_cache_mb: 0 MB holds 0 training pixels"),
    ("- a\n- b\n", "expected a mapping at the top level"),
    ("a: [\n", "not valid YAML"),
])
def test_bad_config_is_one_line_error_and_writes_nothing(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text + "store:\n  url: store\n" if text.startswith(("bogus", "train", "part", "refine",
                                                                         "source")) else text)
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(path)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr
    assert str(path) in lines[0]
    assert not (tmp_path / "store").exists()


def test_missing_config_file(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "plan", str(tmp_path / "no.yaml")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "cannot read config" in proc.stderr


@pytest.mark.slow
def test_plan_prints_blocks_and_left_out(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "plan",
                           str(tiny_config(tmp_path))], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "train_block[L0_0_0]" in out and "train_block[L0_1_0]" in out
    assert "2x1 grid" in out and "left out:" in out


def test_browser_check_on_without_chromium_is_one_line_and_writes_nothing(tmp_path):
    """``browser_check: on`` on a machine without Chromium refuses to start, before any work."""
    path = tiny_config(tmp_path, browser_check="on")
    env = {**__import__("os").environ, "CITYWEB_CHROMIUM": str(tmp_path / "no-chromium")}
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(path)], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "browser_check: on, but" in lines[0] and "no-chromium not found" in lines[0]
    assert not (tmp_path / "store").exists()
    cfg, base = config.load(tiny_config(tmp_path, browser_check="auto"))
    plan = planmod.build(cfg, base)  # auto: no refusal; whether the check runs is decided at expansion
    assert [n.name for n in plan.nodes] == ["synth", "ingest", "partition"]
    assert not any(x["what"] == "viewer_check" for x in plan.left_out)


# ------------------------------------------------------------- the cost model's scheduler (D5)

def _reference_makespan(tasks, n_gpus, trace):
    """The scheduler before it kept one heap per GPU count: every start rescans all ready tasks in
    priority order (quadratic in the blocks), kept to pin the fast one's results."""
    import heapq
    import math

    by = {t.name: t for t in tasks}
    succ = {t.name: [] for t in tasks}
    for t in tasks:
        for d in t.deps:
            succ[d].append(t.name)
    bottom = {}

    def level(name):
        if name not in bottom:
            bottom[name] = by[name].seconds + max((level(s) for s in succ[name]), default=0.0)
        return bottom[name]

    need = {t.name: 0 if t.gpus <= 0 else int(math.ceil(min(t.gpus, n_gpus))) for t in tasks}
    waiting = {t.name: len(t.deps) for t in tasks}
    ready = [(-level(t.name), t.name) for t in tasks if not t.deps]
    heapq.heapify(ready)
    running, free, now, done = [], n_gpus, 0.0, 0
    while done < len(tasks):
        blocked = []
        while ready:
            prio, name = heapq.heappop(ready)
            if need[name] <= free:
                free -= need[name]
                heapq.heappush(running, (now + by[name].seconds, name, need[name]))
                trace.append((now, now + by[name].seconds, name, need[name]))
            else:
                blocked.append((prio, name))
        for item in blocked:
            heapq.heappush(ready, item)
        end, name, k = heapq.heappop(running)
        now, free, done = end, free + k, done + 1
        for s in succ[name]:
            waiting[s] -= 1
            if waiting[s] == 0:
                heapq.heappush(ready, (-level(s), s))
    return now


def _random_dag(rng):
    """Tasks with few distinct durations (ties in priority and end time) and GPU counts 0 to 3."""
    from orchestrator.costmodel import Task

    tasks = []
    for i in range(int(rng.integers(1, 40))):
        earlier = [t.name for t in tasks]
        k = int(rng.integers(0, min(len(earlier), 4) + 1))
        deps = tuple(rng.choice(earlier, size=k, replace=False)) if k else ()
        tasks.append(Task(f"t{int(rng.integers(0, 10**6)):06d}_{i}", "x", float(rng.integers(1, 5)),
                          float(rng.choice([0.0, 0.5, 1.0, 1.0, 2.0, 3.0])), tuple(map(str, deps))))
    rng.shuffle(tasks)
    return tasks


def test_makespan_matches_the_reference_scheduler_on_random_dags():
    import numpy as np

    from orchestrator import costmodel

    rng = np.random.default_rng(0)
    for _ in range(300):
        tasks = _random_dag(rng)
        for n in (1, 2, 3, 5):
            want, got = [], []
            assert costmodel.makespan(tasks, n, trace=got) == _reference_makespan(tasks, n, want)
            assert got == want


# ------------------------------------------------------------------------ the graph's shape (plan)

def test_the_cost_model_predicts_warm_starts_at_their_steps():
    """A train_block or refine node with an earlier artifact to start from (train/refine.warm_start)
    is predicted at warm_steps (refine without phase 1): what it runs when its own key misses."""
    from orchestrator import costmodel
    from orchestrator.costmodel import BlockLoad, graph_nodes

    cfg, base = config.load(TINY, sets=("train.steps=900", "train.warm_steps=100", "refine.steps=600",
                                         "refine.mlp_steps=500", "refine.warm_steps=50"))
    three = [BlockLoad("L0_0_0", 0, 1.0), BlockLoad("L0_1_0", 0, 1.0), BlockLoad("L1_0_0", 1, 1.0, ("L0_0_0", "L0_1_0"))]
    cold = costmodel.predict(cfg, blocks=three, plan=graph_nodes(cfg, three, base))
    plan = graph_nodes(cfg, three, base)
    for n in plan.nodes:
        if n.stage in (planmod.TRAIN_BLOCK, planmod.REFINE):
            n.warm = planmod.Pinned("r1", n.name, "ab" * 32)
    warm = costmodel.predict(cfg, blocks=three, plan=plan)
    secs = lambda p, name: next(t.seconds for t in p.tasks if t.name == name)  # noqa: E731
    assert secs(warm, "train_block[L0_0_0]") < 0.3 * secs(cold, "train_block[L0_0_0]")
    assert secs(warm, "refine") < 0.5 * secs(cold, "refine")
    assert secs(warm, "bake[L0_0_0]") == secs(cold, "bake[L0_0_0]")


def test_plan_names_every_node_and_wires_the_submodels():
    from orchestrator.costmodel import BlockLoad, graph_nodes

    cfg, base = config.load(TINY)
    three = [BlockLoad("L0_0_0", 0, 1.0), BlockLoad("L0_1_0", 0, 1.0), BlockLoad("L1_0_0", 1, 1.0, ("L0_0_0", "L0_1_0"))]
    plan = graph_nodes(cfg, three, base)
    for n in plan.nodes:
        assert n.stage in planmod.STAGES and n.name == planmod.node_name(n.stage, n.block)
    assert [n.stage for n in plan.nodes] == sorted((n.stage for n in plan.nodes), key=planmod.STAGES.index)
    # refined: every bake reads its block of the refine model set, package scores against the same
    assert plan.node("bake[L1_0_0]").inputs["submodel"] == "refine/blocks/L1_0_0"
    assert plan.node("package").inputs["submodel:L0_1_0"] == "refine/blocks/L0_1_0"
    assert plan.node("package").inputs["mlp"] == "refine"
    assert plan.node("lod_distill[L1_0_0]").inputs["child:L0_1_0"] == "train_block[L0_1_0]"
    # one block: no refine, the bake reads what train_block wrote
    one = graph_nodes(cfg, [BlockLoad("L0_0_0", 0, 1.0)], base)
    assert planmod.REFINE not in {n.stage for n in one.nodes}
    assert any(x["what"] == planmod.REFINE and "one block" in x["reason"] for x in one.left_out)
    assert one.node("bake[L0_0_0]").inputs["submodel"] == "train_block[L0_0_0]"
    assert "mlp" not in one.node("package").inputs
