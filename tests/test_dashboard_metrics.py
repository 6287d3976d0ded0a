"""Dashboard metrics: the names Ray's exporter gives them, and the values kept when it drops them."""

import json
import subprocess
import sys
import time

import pytest

from orchestrator import monitor
from orchestrator.store import Store

# Ray's own recorder, with the installed opentelemetry and prometheus_client: what a node's
# metrics endpoint serves for our metrics (docs/metrics.md).
PROBE = """
import json, sys
import prometheus_client
from ray._private.telemetry.open_telemetry_metric_recorder import OpenTelemetryMetricRecorder
from orchestrator import monitor
rec = OpenTelemetryMetricRecorder()
for i, m in enumerate(monitor.METRICS):
    (rec.register_gauge_metric if m.kind == "gauge" else rec.register_counter_metric)(m.name, "d")
    rec.set_metric_value(m.name, {t: "x" for t in m.tags}, 10.0 + i)
print(prometheus_client.generate_latest().decode())
"""


@pytest.mark.slow
def test_every_metric_is_found_under_the_installed_exporters_name():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    for i, m in enumerate(monitor.METRICS):
        assert monitor.scrape(out.stdout, m, **{t: "x" for t in m.tags}) == [10.0 + i], \
            (m.exported(), [ln for ln in out.stdout.splitlines() if m.name in ln])


@pytest.mark.parametrize("text", [
    'ray_cityweb_eval_psnr{node="train_block[L0_0_0]",Version="2.61.0"} 21.25',
    'ray_cityweb_eval_psnr_1{Version="2.61.0",node="train_block[L0_0_0]"} 21.25',
])
def test_scrape_reads_both_exported_forms(text):
    other = 'ray_cityweb_eval_psnr{node="train_block[L0_1_0]"} 3.0\nray_cityweb_eval_psnr_2{node="train_block[L0_0_0]"} 9'
    assert monitor.scrape(text + "\n" + other, monitor.PSNR, node="train_block[L0_0_0]") == [21.25]
    assert monitor.scrape("# HELP ray_cityweb_eval_psnr x\n" + text, monitor.LOSS) == []


def test_counter_names_put_the_unit_before_total():
    assert monitor.NODES.exported() == ("ray_cityweb_nodes_total", "ray_cityweb_nodes_1_total")
    assert monitor.scrape('ray_cityweb_nodes_1_total{stage="bake",outcome="done"} 4.0',
                          monitor.NODES, stage="bake") == [4.0]


def test_watch_log_keeps_the_final_values_and_feeds_the_live_record(tmp_path):
    store = Store(str(tmp_path / "store"))
    store.begin_run("r1")
    log = tmp_path / "log.jsonl"
    seen = []

    def sink(values):
        store.put_live("r1", "train_block[L0_0_0]", values)
        seen.append(values)

    with monitor.watch_log(log, "train_block[L0_0_0]", every_s=0.05, sink=sink, initial={"started": 7.0}) as final:
        assert store.live("r1") == {"train_block[L0_0_0]": {"started": 7.0}}  # the task started: not waiting
        with open(log, "w") as f:
            f.write(json.dumps({"step": 10, "loss": 0.5}) + "\n")
            f.flush()
            deadline = time.time() + 10
            while len(seen) < 2 and time.time() < deadline:
                time.sleep(0.02)
            assert store.live("r1") == {"train_block[L0_0_0]": {"started": 7.0, "step": 10.0, "loss": 0.5}}
            f.write(json.dumps({"event": "progress", "step": 15, "steps": 40, "rays_per_s": 900.5, "eta_s": 12.0,
                                "wall_s": 3.25}) + "\n")
            f.write(json.dumps({"step": 20, "l0_psnr": 21.5, "note": "eval"}) + "\n")
            f.write('{"step": 3')  # a line still being written is not read
    assert final == {"started": 7.0, "step": 20.0, "loss": 0.5, "psnr": 21.5, "steps": 40.0, "rays_per_s": 900.5,
                     "eta_s": 12.0, "wall_s": 3.25}
    assert seen[-1] == final
    store.finish_run("r1", "succeeded")
    assert store.live("r1") == {}
