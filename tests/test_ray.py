"""The orchestrator on real Ray: an embedded single node, and a loopback cluster under
``ray job submit`` with token authentication on, watched through the dashboard and Prometheus."""

import json
import os
import pty
import re
import threading
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

from test_orchestrator import tiny_config

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def orchestrator(*args, cwd, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=timeout)


def test_embedded_run_then_rerun_from_cache(tmp_path):
    """The whole graph on embedded Ray, the browser check included (Chromium inside a Ray task;
    CI installs Chromium, so the check is on there); then a rerun served from the store."""
    from workers import viewer_check

    browser = viewer_check.available()[0] or bool(os.environ.get("CI"))
    cfg = tiny_config(tmp_path, browser_check="on" if browser else "off")
    n = 12 if browser else 11  # 2 blocks: a gather and a train_block each
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    first = orchestrator("run", str(cfg), cwd=tmp_path, env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    assert f"{n} nodes: {n} computed, 0 cached, 0 failed" in first.stdout
    assert "train_block[L0_0_0]: done" in first.stderr  # driver progress
    assert not re.search(r"[\x00-\x08\x0b-\x1f\x7f]", first.stdout + first.stderr)  # no TTY: plain lines
    assert re.search(r"predicted: \d+ s.* on 2 worker slots", first.stdout)
    assert re.search(r"succeeded in \d+ s", first.stdout)
    second = orchestrator("run", str(cfg), cwd=tmp_path, env=env)
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"{n} nodes: 0 computed, {n} cached, 0 failed" in second.stdout
    assert "(cache)" in second.stdout  # no Ray needed when everything is stored
    status = orchestrator("status", str(cfg), cwd=tmp_path, env=env)
    assert status.returncode == 0 and "succeeded" in status.stdout
    # the held-out view sees the footprint through fields of 12 steps (fog); the blocks' floors
    # leave no background there (docs/design.md §8.1), whatever the fields left open
    quality = json.loads((tmp_path / "scenes" / "tiny" / "manifest.json").read_text())["quality"]
    assert quality["background_px_in_footprint"] == 0 and "background_px_in_footprint_fields" in quality
    if browser:
        check = tmp_path / "scenes" / "tiny" / "check"
        rows = json.loads((check / "browser_vs_reference.json").read_text())["views"]
        assert len(rows) == 1 and rows[0]["psnr"] >= 35.0 and rows[0]["cut_matches"]
        levels = len(json.loads((tmp_path / "scenes" / "tiny" / "manifest.json").read_text())["levels"])
        shots = ["blocks.png", "far.png", "view.png"] if levels > 1 else ["blocks.png", "view.png"]
        assert sorted(p.name for p in (check / "screenshots").iterdir()) == shots
        rep = orchestrator("report", str(cfg), "--out", str(tmp_path / "report"), cwd=tmp_path, env=env)
        assert rep.returncode == 0, rep.stderr[-3000:]
        table = json.loads((tmp_path / "report" / "report.json").read_text())
        assert [r["psnr"] for r in table["browser_vs_reference"]] == [rows[0]["psnr"]]
        assert table["plots"]["browser_vs_reference"]
        listed = [s["name"] for s in table["screenshots"]]  # the check's order, copied beside the page
        assert listed == [f"screenshots/{n}" for n in ("view.png", "blocks.png", "far.png") if n in shots]
        assert all((tmp_path / "report" / s["file"]).is_file() for s in table["screenshots"])


def test_progress_under_a_terminal_and_status_watch(tmp_path):
    """``run`` under a pseudo-terminal draws a training node's progress before the node ends, and
    ``status --watch`` from another process (no terminal) follows its step count as it grows; the
    run's ``--set`` is in its record."""
    cfg = tiny_config(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["CITYWEB_PROGRESS_S"] = "0.5"
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator", "run", str(cfg), "--set", "train.steps=400"],
                            cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave)
    os.close(slave)
    chunks = []

    def read():
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # the other end closed
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    store = tmp_path / "store" / "runs"
    deadline = time.time() + 120
    while time.time() < deadline and not (store.is_dir() and any(store.glob("tiny-*.json"))):
        time.sleep(0.2)
    watch = orchestrator("status", str(cfg), "--watch", "0.5", cwd=tmp_path, env=env, timeout=600)
    assert proc.wait(timeout=600) == 0
    reader.join(timeout=10)
    os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    done = text.index("train_block[L0_0_0]: done")
    bar = re.search(r"\| train_block\[L0_0_0\]: step (\d+)/400 \(\d+%\)", text)
    assert bar and int(bar.group(1)) < 400 and bar.start() < done, text[-3000:]
    assert "\r" in text[:done]  # redrawn in place
    assert watch.returncode == 0, watch.stderr[-2000:]
    assert not re.search(r"[\x00-\x08\x0b-\x1f\x7f]", watch.stdout)
    steps = [int(m) for m in re.findall(r"train_block\[L0_0_0\]: step (\d+)/400", watch.stdout)]
    assert len(set(steps)) >= 2 and steps == sorted(steps), watch.stdout[-3000:]
    rec = json.loads(next(store.glob("tiny-*.json")).read_text())
    assert rec["meta"]["overrides"] == ["train.steps=400"] and rec["state"] == "succeeded"


def _get(url, token, timeout=10):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return r.read().decode()


@pytest.fixture
def loopback_cluster(tmp_path):
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    env.pop("RAY_ADDRESS", None)
    subprocess.run(["ray", "get-auth-token", "--generate"], env=env, capture_output=True,
                   timeout=60)
    token = (Path.home() / ".ray" / "auth_token").read_text().strip()
    gcs, dash, metrics = free_port(), free_port(), free_port()
    start = subprocess.run(
        ["ray", "start", "--head", "--node-ip-address=127.0.0.1", f"--port={gcs}",
         "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
         f"--metrics-export-port={metrics}", "--num-cpus=2", "--disable-usage-stats"],
        env=env, capture_output=True, text=True, timeout=180)
    assert start.returncode == 0, start.stderr[-3000:]
    try:
        yield {"env": env, "token": token, "dashboard": f"http://127.0.0.1:{dash}",
               "metrics": f"http://127.0.0.1:{metrics}/metrics"}
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, capture_output=True, timeout=120)


def test_job_submit_on_loopback_cluster(tmp_path, loopback_cluster):
    """The README's cluster command, from a project folder whose config keeps its store relative
    (``.store``): without ``--store`` the job refuses up front (the store would land in Ray's
    temporary copy of the working dir); with it, the store and scene stay in the project, where
    a local rerun finds every node cached."""
    c = loopback_cluster
    project = tmp_path / "project"
    (project / "configs").mkdir(parents=True)
    (project / ".gitignore").write_text("/configs/.store/\n/configs/scenes/\n")
    data = yaml.safe_load(tiny_config(tmp_path).read_text())
    data["store"]["url"] = ".store"
    (project / "configs" / "tiny.yaml").write_text(yaml.safe_dump(data))
    env = {**c["env"], "RAY_API_SERVER_ADDRESS": c["dashboard"]}

    def submit(sub_id, *extra):
        for attempt in range(30):  # the head's job agent may still be starting
            proc = subprocess.run(
                ["ray", "job", "submit", "--submission-id", f"{sub_id}-{attempt}", "--working-dir",
                 ".", "--", sys.executable, "-m", "orchestrator", "run", "configs/tiny.yaml", *extra],
                env=env, cwd=project, capture_output=True, text=True, timeout=600)
            if "No available agent" not in proc.stdout + proc.stderr:
                return proc
            time.sleep(2)
        return proc

    refused = submit("cityweb-refused")
    assert refused.returncode != 0
    assert "Ray's temporary copy of the job's working dir" in refused.stdout + refused.stderr
    assert not (project / "configs" / ".store").exists()
    job = submit("cityweb-test", "--store", str(project / "configs" / ".store"))
    assert job.returncode == 0, (job.stdout + job.stderr)[-4000:]
    assert "succeeded" in job.stdout
    # A per-block custom metric reaches the node's Prometheus endpoint, under whichever name the
    # installed exporter gives it (orchestrator.monitor.Metric.exported, docs/metrics.md);
    # read at once, while the exporter still holds the job's gauges (a slow suite once lost them).
    from orchestrator import monitor

    node = "train_block[L0_0_0]"
    deadline = time.time() + 90
    psnr: list[float] = []
    while time.time() < deadline and not psnr:
        psnr = monitor.scrape(_get(c["metrics"], c["token"]), monitor.PSNR, node=node)
        if not psnr:
            time.sleep(3)
    assert psnr, f"per-block PSNR metric not exported under any of {monitor.PSNR.exported()}"
    assert psnr[0] > 0
    assert (project / "configs" / "scenes" / "tiny" / "manifest.json").is_file()
    # Artifacts are in the store: every node has an action whose outputs verify.
    from orchestrator.store import Store

    store = Store(str(project / "configs" / ".store"))
    runs = [r for r in store.list_runs() if r.get("state") == "succeeded"]
    assert runs and all(n["state"] == "done" for n in runs[-1]["nodes"].values())
    assert store.verify().ok
    local = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    again = orchestrator("run", "configs/tiny.yaml", cwd=project, env=local)
    assert again.returncode == 0, again.stderr[-3000:]
    assert " 0 computed, " in again.stdout and "(cache)" in again.stdout
    # The dashboard's job API lists the job (token required: auth stays on).
    jobs = json.loads(_get(f"{c['dashboard']}/api/jobs/", c["token"]))
    assert any(j.get("submission_id", "").startswith("cityweb-test") and j["status"] == "SUCCEEDED"
               for j in jobs)
    with pytest.raises(urllib.error.HTTPError):
        urllib.request.urlopen(f"{c['dashboard']}/api/jobs/", timeout=10)
    # The run record keeps the same final values, whatever the exporter did with them.
    live = runs[0]["nodes"][node]["live"]
    assert live["psnr"] == pytest.approx(psnr[0]) and live["step"] > 0


def test_partition_spreads_its_cameras_over_ray_tasks(tmp_path):
    """Inside a Ray graph the partition's per-camera work runs as Ray tasks (workers.common.parallel_map),
    with the same artifact as a serial run."""
    from conftest import aerial_world, write_capture
    from workers import ingest, partition
    from workers.common import parse

    cap = write_capture(tmp_path / "src", aerial_world(size=(40, 30), rings=((70.0, 50.0, 24), (45.0, 80.0, 16))))
    ingest.run(ingest.Recipe(), {"source": cap.path}, tmp_path / "scene")
    recipe = {"grid": [3, 2], "min_block_pixels": 4.0}
    partition.run(parse(partition.Recipe, recipe, "partition"), {"scene": tmp_path / "scene"}, tmp_path / "serial")
    script = f"""
import ray
from ray.util.state import list_tasks
from workers import partition
from workers.common import parse
ray.init(num_cpus=2)
@ray.remote(num_cpus=1)
def node():
    partition.TASK_WORK_S = 1e-3  # tiny images: spread them anyway
    partition.run(parse(partition.Recipe, {recipe!r}, "partition"), {{"scene": {str(tmp_path / "scene")!r}}},
                  {str(tmp_path / "ray")!r})
ray.get(node.remote())
import time
time.sleep(2)  # task events reach the state API in batches
tasks = list_tasks(address=ray.get_runtime_context().gcs_address, limit=1000)
print("chunks", sum(t.func_or_class_name == "_map_chunk" for t in tasks))
"""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split("chunks")[-1]) >= 2
    for a in sorted((tmp_path / "serial").rglob("*")):
        if a.is_file():
            assert a.read_bytes() == (tmp_path / "ray" / a.relative_to(tmp_path / "serial")).read_bytes(), a.name
