"""Fault tolerance on a real two-node Ray cluster on loopback (docs/design.md §9, §10).

A head (1 CPU, resource ``head_node``) and a second node (2 CPUs, resource ``worker_node``) on
127.0.0.1, token authentication on, one shared store (``store.shared: true``: both nodes see the
same folder). Three blocks train at once, so their tasks land on both nodes (Ray's task records
say where each attempt ran). Then:

1. the second node dies mid-training (its raylet is killed by PID; on one machine ``ray stop``
   cannot pick a node): Ray retries the lost tasks on the head, they resume from their last
   checkpoint in the store (at most ``ckpt_every`` steps lost), and the run succeeds;
2. the driver dies mid-run (SIGKILL, during the bakes of a changed bake recipe): the rerun finds
   every node that had finished in the store and recomputes only the rest;
3. one worker of a two-worker joint refinement (Ray Train) dies (SIGKILL of its process): Ray Train
   restarts the group, which resumes from the newest step both workers saved in the store.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

from orchestrator.store import Store

pytestmark = [pytest.mark.ray, pytest.mark.slow]

TINY = Path(__file__).parent / "configs" / "tiny.yaml"
# long enough that a poll of the dashboard (a second or more on a loaded 2-core machine) finds
# tasks mid training on both nodes: at 150 steps a block trained in 2.6 s and the poll missed it
STEPS, CKPT_EVERY = 900, 30


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fault_config(root: Path, name: str = "faults.yaml", **sections) -> Path:
    data = yaml.safe_load(TINY.read_text())
    data["partition"].update(grid=[3, 1], lod="none")
    data["train"].update(steps=STEPS, ckpt_every=CKPT_EVERY, rays_per_batch=64, samples=32, eval_every=0,
                         eval_max_views=1, grid_resolution=16, triplane_resolution=32, occupancy_resolution=16,
                         grid_log2_hashmap_size=12, plane_log2_hashmap_size=12, sparsity_points=256)
    data["refine"].update(mlp_steps=4, steps=4, rays_per_batch=64, mlp_pool=512, mlp_batch=128, eval_max_views=1,
                          eval_scale=0.5, eval_lod=False)
    data["bake"].update(occupancy_max_rays=1024, eval_max_views=0)
    data["package"] = {}
    data["store"] = {"url": str(root / "store"), "shared": True}
    data["ray"] = {"address": "auto", "dashboard": False}
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    path = root / name
    path.write_text(yaml.safe_dump(data))
    return path


class Cluster:
    def __init__(self, root: Path):
        # =1: a head started with =0 (the embedded single-node setting) refuses other nodes
        self.env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1",
                    # notice a dead node within seconds, not the default ~30 s
                    "RAY_health_check_period_ms": "1000", "RAY_health_check_failure_threshold": "3",
                    "RAY_health_check_timeout_ms": "2000"}
        self.env.pop("RAY_ADDRESS", None)
        subprocess.run(["ray", "get-auth-token", "--generate"], env=self.env, capture_output=True, timeout=60)
        self.token = (Path.home() / ".ray" / "auth_token").read_text().strip()
        self.gcs, dash, self.nm_port = free_port(), free_port(), free_port()
        self.dashboard = f"http://127.0.0.1:{dash}"
        head = subprocess.run(
            ["ray", "start", "--head", "--node-ip-address=127.0.0.1", f"--port={self.gcs}",
             "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}", "--num-cpus=1",
             '--resources={"head_node": 1}', "--disable-usage-stats"],
            env=self.env, capture_output=True, text=True, timeout=180)
        assert head.returncode == 0, head.stderr[-3000:]
        worker = subprocess.run(
            ["ray", "start", f"--address=127.0.0.1:{self.gcs}", "--node-ip-address=127.0.0.1", "--num-cpus=2",
             '--resources={"worker_node": 2}', f"--node-manager-port={self.nm_port}", "--disable-usage-stats"],
            env=self.env, capture_output=True, text=True, timeout=180)
        assert worker.returncode == 0, worker.stderr[-3000:]
        self.head_id = self.worker_id = None
        deadline = time.time() + 60
        while time.time() < deadline and not (self.head_id and self.worker_id):
            for n in self.nodes():
                res = n.get("resources_total") or {}
                if n.get("state") == "ALIVE" and "worker_node" in res:
                    self.worker_id = n["node_id"]
                elif n.get("state") == "ALIVE" and "head_node" in res:
                    self.head_id = n["node_id"]
            time.sleep(1)
        assert self.head_id and self.worker_id, self.nodes()

    def get(self, path: str):
        req = urllib.request.Request(self.dashboard + path, headers={"Authorization": f"Bearer {self.token}"})
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read())

    def _state(self, what: str, **filters) -> list[dict]:
        params = [("detail", "1"), ("limit", "10000")]
        for k, v in filters.items():
            params += [("filter_keys", k), ("filter_predicates", "="), ("filter_values", v)]
        try:
            data = self.get(f"/api/v0/{what}?" + urllib.parse.urlencode(params))
        except OSError:
            return []
        d = data.get("data", data)
        while isinstance(d, dict) and "result" in d:
            d = d["result"]
        return d if isinstance(d, list) else []

    def nodes(self) -> list[dict]:
        return self._state("nodes")

    def tasks(self, **filters) -> list[dict]:
        return self._state("tasks", **filters)

    def raylet_pid(self) -> int:
        for p in Path("/proc").iterdir():
            if not p.name.isdigit():
                continue
            try:
                cmd = (p / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if cmd and cmd[0].endswith(b"raylet") and f"--node_manager_port={self.nm_port}".encode() in cmd:
                return int(p.name)
        raise AssertionError("the second node's raylet is not running")

    def stop(self) -> None:
        subprocess.run(["ray", "stop", "--force"], env=self.env, capture_output=True, timeout=120)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("ray"))
    try:
        yield c
    finally:
        c.stop()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("faults")


def driver_env(cluster: Cluster) -> dict:
    """The driver's environment as in a cluster's head pod: the CLI sets its own defaults."""
    return {k: v for k, v in cluster.env.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}


def driver(cluster: Cluster, cfg: Path, log: Path) -> subprocess.Popen:
    out = open(log, "w")
    return subprocess.Popen([sys.executable, "-m", "orchestrator", "run", str(cfg), "--address",
                             f"127.0.0.1:{cluster.gcs}"], stdout=out, stderr=subprocess.STDOUT,
                            env=driver_env(cluster), cwd=cfg.parent, start_new_session=True)


def latest_run(store: Store, prefix: str = "") -> dict:
    runs = [r for r in store.list_runs() if r["run_id"].startswith(prefix)]
    return runs[-1] if runs else {"nodes": {}}


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None):
    deadline = time.time() + timeout
    while time.time() < deadline:
        got = cond()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"driver exited ({proc.returncode}) while waiting for {what}:\n"
                                 + (log.read_text()[-3000:] if log else ""))
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}" + (f":\n{log.read_text()[-3000:]}" if log else ""))


def test_lost_node_mid_training_resumes_from_checkpoints(cluster, workdir):
    cfg = fault_config(workdir)
    store = Store(workdir / "store")
    log = workdir / "run1.log"
    proc = driver(cluster, cfg, log)
    try:
        def worker_tasks_checkpointed():
            running = [t for t in cluster.tasks(state="RUNNING") if t.get("name", "").startswith("train_block[")]
            on_worker = {t["name"] for t in running if t.get("node_id") == cluster.worker_id}
            on_head = {t["name"] for t in running if t.get("node_id") == cluster.head_id}
            if not on_worker or not on_head:
                return None
            nodes = latest_run(store).get("nodes", {})
            steps = {}
            for name in on_worker:
                key = nodes.get(name, {}).get("key")
                done = store.checkpointer(key).steps() if key else []
                if not done:
                    return None
                steps[name] = max(done)
            # only tasks well before their end are mid training: one near it may finish before the
            # kill lands (then it is not lost, and proves nothing)
            on_worker = {n for n in on_worker if steps[n] < STEPS - 2 * CKPT_EVERY}
            return (on_worker, on_head, steps) if on_worker else None

        on_worker, on_head, ckpt_before = wait_for(worker_tasks_checkpointed, 240,
                                                    "train tasks on both nodes with a checkpoint", proc, log)
        pid = cluster.raylet_pid()
        os.kill(pid, signal.SIGKILL)
        killed_at = time.time()
        nodes = latest_run(store)["nodes"]
        keys = {name: nodes[name]["key"] for name in on_worker}
        at_kill = {n: max(store.checkpointer(k).steps() or [0]) for n, k in keys.items()}
        time.sleep(5)  # the lost node's workers see their raylet gone and exit; did any save more?
        settled = {n: max(store.checkpointer(k).steps() or [0]) for n, k in keys.items()}
        rc = proc.wait(timeout=420)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    out = log.read_text()
    assert rc == 0, out[-4000:]
    assert re.search(r"\d+ nodes: \d+ computed, 0 cached, 0 failed", out), out[-2000:]
    rec = latest_run(store)
    assert rec["state"] == "succeeded" and all(n["state"] == "done" for n in rec["nodes"].values())
    # where the attempts ran: Ray's task records (the lost attempts on the second node)
    attempts = [t for t in cluster.tasks() if t.get("name", "").startswith("train_block[")]
    used = {t.get("node_id") for t in attempts}
    assert {cluster.head_id, cluster.worker_id} <= used, attempts
    lost = [t for t in attempts if t.get("node_id") == cluster.worker_id and t.get("name") in on_worker]
    assert lost and all(t.get("state") == "FAILED" for t in lost), lost
    evidence = {}
    for name in on_worker:
        node = rec["nodes"][name]
        assert node["node_id"] == cluster.head_id, "retried on the surviving node"
        lines = [json.loads(x) for x in (store.materialize(node["outputs"]) / "log.jsonl").read_text().splitlines()]
        resumed = [x for x in lines if x.get("event") == "resumed"]
        assert resumed, f"{name} did not resume from a checkpoint"
        first = resumed[-1]["from_step"]
        assert first > 0 and first >= ckpt_before[name], (name, first, ckpt_before)
        assert node["metrics"]["steps"] == STEPS
        evidence[name] = {"checkpoint_when_polled": ckpt_before[name], "checkpoint_at_kill": at_kill[name],
                          "checkpoint_5s_after_kill": settled[name], "resumed_from": first,
                          "steps_lost_at_most": CKPT_EVERY - 1}
    assert store.verify().ok
    # the record for the report
    (workdir / "fault_evidence.json").write_text(json.dumps({
        "nodes": {"head": cluster.head_id, "worker": cluster.worker_id},
        "train_tasks_on_worker_at_kill": sorted(on_worker), "train_tasks_on_head_at_kill": sorted(on_head),
        "attempts": [{k: t.get(k) for k in ("name", "node_id", "state", "attempt_number")} for t in attempts],
        "resumed": evidence, "run_seconds_after_kill": round(time.time() - killed_at, 1)}, indent=1))
    print(json.dumps(evidence))


def test_lost_driver_rerun_recomputes_nothing_finished(cluster, workdir):
    base = fault_config(workdir)
    store = Store(workdir / "store")
    if latest_run(store).get("state") != "succeeded":  # run alone: build the trained state first
        first = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(base), "--address",
                                f"127.0.0.1:{cluster.gcs}"], capture_output=True, text=True, env=driver_env(cluster),
                               timeout=600, cwd=workdir)
        assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    # a changed bake recipe: bakes and package rerun, everything before them is in the store;
    # the package scores the scene on held-out views, so the kill lands before it is done
    cfg = fault_config(workdir, "faults-b.yaml", bake={"alpha_threshold": 0.02},
                       package={"eval_max_views": 2})
    log = workdir / "run2.log"
    proc = driver(cluster, cfg, log)
    try:
        def some_bakes_done():
            nodes = latest_run(store).get("nodes", {})
            bakes = [n for k, n in nodes.items() if k.startswith("bake[")]
            done = [n for n in bakes if n["state"] == "done"]
            unfinished = [n for n in nodes.values() if n["state"] not in ("done", "cached")]
            return nodes if done and unfinished else None

        wait_for(some_bakes_done, 300, "a bake done, the run not", proc, log)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        killed = latest_run(store)  # what the dead driver recorded as finished
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    finished = {k for k, n in killed["nodes"].items() if n["state"] in ("done", "cached")}
    computed_before = {k for k, n in killed["nodes"].items() if n["state"] == "done"}
    assert any(k.startswith("bake[") for k in computed_before)
    rerun = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(cfg), "--address",
                            f"127.0.0.1:{cluster.gcs}"], capture_output=True, text=True, env=driver_env(cluster),
                           timeout=600, cwd=workdir)
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    rec = latest_run(store)
    assert rec["run_id"] != killed["run_id"] and rec["state"] == "succeeded"
    cached = {k for k, n in rec["nodes"].items() if n["state"] == "cached"}
    computed = {k for k, n in rec["nodes"].items() if n["state"] == "done"}
    assert finished <= cached, f"recomputed finished nodes: {finished - cached}"
    # a task the driver had started may still have recorded its action after the kill: cached too
    assert computed == set(rec["nodes"]) - cached and "package" in computed
    m = re.search(r"(\d+) nodes: (\d+) computed, (\d+) cached, 0 failed", rerun.stdout)
    assert m and int(m.group(3)) == len(cached) and int(m.group(2)) == len(computed)
    with open(workdir / "fault_evidence.json", "a") as f:
        f.write(json.dumps({"driver_kill": {"finished_before_kill": sorted(finished),
                                            "rerun_cached": len(cached), "rerun_computed": sorted(computed)}}))
    print(f"driver kill: {len(finished)} finished nodes cached on rerun, computed {sorted(computed)}")


def ray_train_worker_pids() -> list[int]:
    """PIDs of the Ray Train worker actors running on this machine."""
    pids = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            cmd = (p / "cmdline").read_bytes()
        except OSError:
            continue
        if cmd.startswith(b"ray::RayTrainWorker"):
            pids.append(int(p.name))
    return sorted(pids)


def test_lost_refine_worker_resumes_the_group(cluster, workdir):
    """Joint refinement on 2 Ray Train workers (issue 19): one worker SIGKILLed mid-refinement; Ray
    Train restarts the group, which resumes from the newest step both workers saved in the store,
    and the run succeeds."""
    from orchestrator.hashing import hash_struct

    # half a CPU per worker: the group fits the head alone (the first test killed the second node)
    cfg = fault_config(workdir, "faults-g.yaml", refine={"workers": 2, "steps": 1000, "ckpt_every": 25},
                       resources={"refine": {"num_cpus": 0.5}})
    store = Store(workdir / "store")
    log = workdir / "run3.log"
    proc = driver(cluster, cfg, log)
    try:
        def both_saved():
            node = latest_run(store, "").get("nodes", {}).get("refine", {})
            if not node.get("key") or node.get("state") != "running":
                return None
            parts = [store.checkpointer(hash_struct(["CheckpointPart", node["key"], f"worker-{r}-of-2"]))
                     for r in range(2)]
            steps = [max(p.steps() or [0]) for p in parts]
            pids = ray_train_worker_pids()
            return (steps, pids) if min(steps) >= 50 and len(pids) == 2 else None

        steps, pids = wait_for(both_saved, 420, "both refine workers past a checkpoint", proc, log)
        os.kill(pids[-1], signal.SIGKILL)
        rc = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    out = log.read_text()
    assert rc == 0, out[-4000:]
    rec = latest_run(store)
    node = rec["nodes"]["refine"]
    assert rec["state"] == "succeeded" and node["state"] == "done"
    assert node["metrics"]["workers"] == 2 and node["metrics"]["steps"] == 1000
    lines = [json.loads(x) for x in (store.materialize(node["outputs"]) / "log.jsonl").read_text().splitlines()]
    resumed = [x["from_step"] for x in lines if x.get("event") == "resumed"]
    assert resumed and resumed[-1] >= min(steps), (resumed, steps)
    with open(workdir / "fault_evidence.json", "a") as f:
        f.write(json.dumps({"refine_worker_kill": {"saved_when_killed": steps, "resumed_from": resumed[-1]}}))
    print(f"refine worker kill: saved {steps}, resumed from {resumed[-1]}")
