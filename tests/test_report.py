"""The run report, generated from a real tiny run (tests/configs/tiny.yaml, store under tmp_path):
the page opens from disk and every plot is a valid PNG, and report.json is the runs' logs."""

from __future__ import annotations

import json
import math
import os
import re
import struct
import zlib
from pathlib import Path

import pytest

from orchestrator import config, plan as planmod, report
from orchestrator.dag import Driver
from orchestrator.store import Store
from test_orchestrator import tiny_config

# every plot a full tiny run (train, refine, bake, package) draws; browser_vs_reference has no data
EXPECTED_PLOTS = {"error_vs_time_blocks", "error_vs_time_stages", "stage_times", "baked_vs_trained", "sizes",
                  "render_work_precision", "bake_work_precision"}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    old = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # one thread: two cores shared by many processes
    try:
        path = tiny_config(tmp, train={"steps": 4, "eval_every": 2, "ckpt_every": 2},
                           refine={"mlp_steps": 4, "steps": 4, "ckpt_every": 2}, package={"eval_max_views": 1})
        cfg, base = config.load(path)
        store = Store(cfg.store.url)
        plan = planmod.build(cfg, base)
        store.begin_run("r1", {"config": str(path)})
        runs = Driver(plan, store, lambda n, f: planmod.expand(cfg, plan, n, f), "r1", use_ray=False).run()
        assert all(r.state.value == "done" for r in runs.values()), {k: r.error for k, r in runs.items()}
        store.finish_run("r1", "succeeded")
        page = report.write_report(store, store.get_run("r1"), tmp / "out")
    finally:
        if old is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = old
    return store, path, page


def _check_png(path: Path) -> tuple[int, int]:
    """Signature, every chunk's CRC, IHDR first and IEND last, and the pixels inflate."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, chunks, idat = 8, [], b""
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) == crc, f"{path}: bad CRC in {kind!r}"
        chunks.append(kind)
        if kind == b"IDAT":
            idat += body
        pos += 12 + n
    assert chunks[0] == b"IHDR" and chunks[-1] == b"IEND", path
    w, h, depth, ctype = struct.unpack(">IIBB", data[16:26])
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[ctype]
    assert len(zlib.decompress(idat)) == h * (1 + w * channels * depth // 8), path
    return w, h


def test_page_opens_from_disk_and_shows_every_plot(tiny_run):
    _, _, page = tiny_run
    text = page.read_text()
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]+)"', text)
    assert {Path(s).stem for s in srcs} == EXPECTED_PLOTS
    for s in srcs:
        assert "/" not in s and ":" not in s, s  # a file beside the page, no URL
        w, h = _check_png(page.parent / s)
        assert w > 100 and h > 100
    for ref in re.findall(r'(?:href|src)="([^"]+)"', text):
        assert (page.parent / ref).is_file(), ref
    assert "http:" not in text and "https:" not in text and "<script" not in text
    assert "Browser against reference: not in this run" in text
    table = json.loads((page.parent / "report.json").read_text())
    assert {k for k, v in table["plots"].items() if v} == EXPECTED_PLOTS
    assert table["plots"]["browser_vs_reference"] is None


def _log_lines(store: Store, digest: str) -> list[dict] | None:
    tree = store.open_tree(digest)
    if "log.jsonl" not in tree.files:
        return None
    return [json.loads(x) for x in store.get_bytes(tree.files["log.jsonl"].digest).decode().splitlines() if x.strip()]


def _evals(lines: list[dict]) -> list[dict]:
    return [x for x in lines if x.get("event", "eval") == "eval" and ("psnr" in x or "l0_psnr" in x)]


def test_report_json_is_the_run_logs(tiny_run):
    store, _, page = tiny_run
    table = json.loads((page.parent / "report.json").read_text())
    run = store.get_run("r1")
    nodes = run["nodes"]
    assert table["run"]["run_id"] == "r1" and table["run"]["states"] == {"done": len(nodes)}
    # every node whose output has a log.jsonl has its curve: the log's evaluation lines
    logged = {k: _evals(ls) for k, n in nodes.items() if (ls := _log_lines(store, n["outputs"])) is not None}
    assert set(table["curves"]) == {k for k, v in logged.items() if v}
    train = {k: n for k, n in nodes.items() if n["stage"] == "train_block"}
    assert len(train) == 2 and set(train) <= set(table["curves"])
    for name, lines in logged.items():
        pts = table["curves"].get(name, {}).get("points", [])
        assert len(pts) == len(lines)
        for p, x in zip(pts, lines):
            assert (p["step"], p["wall_s"]) == (x["step"], x["wall_s"])
            assert p["psnr"] == x.get("psnr", x.get("l0_psnr"))
            assert p["ssim"] == x.get("ssim", x.get("l0_ssim"))
    for name in train:
        lines, pts = logged[name], table["curves"][name]["points"]
        assert [p["step"] for p in pts] == [2, 4]
        for p, x in zip(pts, lines):
            for k in ("loss", "lpips", "psnr_pooled", "eval_pixels"):
                assert p[k] == x[k], (name, k)
            assert p["train_s"] == pytest.approx(x["step"] * 256 / x["rays_per_s"])
    # the stage curve pools the blocks' squared errors over their eval pixels
    stage = {r["step"]: r for r in table["stage_curves"]["train_block"]}
    for step in (2, 4):
        xs = [next(x for x in logged[k] if x["step"] == step) for k in train]
        mse = sum(x["eval_pixels"] * 10 ** (-x["psnr_pooled"] / 10) for x in xs) / sum(x["eval_pixels"] for x in xs)
        assert stage[step]["psnr"] == pytest.approx(-10 * math.log10(mse))
        assert stage[step]["wall_s"] == max(x["wall_s"] for x in xs)
        assert stage[step]["sum_wall_s"] == pytest.approx(sum(x["wall_s"] for x in xs))
    rows = {r["node"]: r for r in table["nodes"]}
    by_output = {n["outputs"]: k for k, n in nodes.items()}
    for name, n in nodes.items():
        assert rows[name]["wall_s"] == n["wall_s"] and rows[name]["state"] == n["state"]
        assert rows[name]["bytes"] == store.open_tree(n["outputs"]).size
        # the timeline is the measured one: when each task body ran, after its inputs ended, for at
        # least its compute time (the rest is storing the output)
        assert rows[name]["start_s"] == pytest.approx(n["started"] - run["created"])
        assert rows[name]["end_s"] == pytest.approx(n["ended"] - run["created"])
        ends = [rows[by_output[d]]["end_s"] for d in n["inputs"] if d in by_output]
        assert rows[name]["start_s"] >= max(ends, default=0.0)
        assert rows[name]["end_s"] - rows[name]["start_s"] >= n["wall_s"] - 1e-3
    ov = table["overhead"]
    assert ov["timeline"] == "measured"
    assert ov["compute_s"] == pytest.approx(sum(n["wall_s"] for n in nodes.values()))
    assert ov["run_wall_s"] == pytest.approx(run["finished"] - run["created"])
    assert ov["compute_s"] <= ov["critical_path_s"] <= ov["run_wall_s"]  # one process: serial
    # baked against trained, from the bake nodes' metrics
    bakes = {b["node"]: b for b in table["baked_vs_trained"]}
    assert set(bakes) == {k for k, n in nodes.items() if n["stage"] == "bake"} and bakes
    for name, b in bakes.items():
        m = nodes[name]["metrics"]
        assert b["bytes"] == m["bytes"] and b["psnr_baked_vs_trained"] == m["psnr_baked_vs_trained"]
        assert b["psnr_train_log"] == table["curves"][f"train_block[{b['block']}]"]["points"][-1]["psnr"]
    pkg = next(k for k, n in nodes.items() if n["stage"] == "package")
    assert table["package"]["node"] == pkg
    assert table["package"]["quality"]["baked_psnr"] == nodes[pkg]["metrics"]["baked_psnr"]
    # rendering work-precision from a trained block: more samples, closer to the reference
    wp = table["work_precision"]["render"]
    assert len(wp) >= 3 and sum(r["trained"] for r in wp) == 1
    spr = [r["samples_per_ray"] for r in wp]
    assert spr == sorted(spr) and wp[-1]["rmse_vs_ref"] <= wp[0]["rmse_vs_ref"]


def test_cache_hit_rerun_report(tiny_run, tmp_path):
    store, path, _ = tiny_run
    cfg, base = config.load(path)
    plan = planmod.build(cfg, base)
    store.begin_run("r2")
    runs = Driver(plan, store, lambda n, f: planmod.expand(cfg, plan, n, f), "r2", use_ray=False).run()
    store.finish_run("r2", "succeeded")
    assert {r.state.value for r in runs.values()} == {"cached"}
    page = report.write_report(store, store.get_run("r2"), tmp_path / "r2", work_precision=False)
    table = json.loads((page.parent / "report.json").read_text())
    ov = table["overhead"]
    assert ov["compute_s"] == 0 and ov["critical_path_s"] == 0 and ov["cached_compute_s"] > 0
    assert all(r["cached"] for r in table["stage_curves"]["train_block"])
    assert table["curves"] == json.loads((tiny_run[2].parent / "report.json").read_text())["curves"]
    for s in re.findall(r'<img[^>]*\ssrc="([^"]+)"', page.read_text()):
        _check_png(page.parent / s)
    assert "Rendering work&ndash;precision: not computed" in page.read_text()


def test_cli_report_writes_the_folder(tiny_run, tmp_path):
    from orchestrator import cli

    _, path, _ = tiny_run
    assert cli.main(["report", str(path), "--run", "r1", "--out", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "index.html").is_file() and (tmp_path / "rep" / "report.json").is_file()
    assert cli.main(["report", str(path), "--run", "nope", "--out", str(tmp_path / "x")]) == 2


def test_plots_from_synthetic_numbers(tmp_path):
    """The bake and browser plots (and the absent cases) without a run that has those stages."""
    sweep = [{"block": "L0_0_0", "S": s, "T": 2 * s, "bytes": 1000 * s ** 2, "psnr_baked_vs_trained": 20 + 3 * k}
             for k, s in enumerate((16, 32, 64))]
    out = report.plot_bake_work_precision(sweep, tmp_path / "b.png")
    assert out == tmp_path / "b.png"
    w, h = _check_png(out)
    assert w > 100 and h > 100
    assert report.plot_bake_work_precision([], tmp_path / "none.png") is None
    table = {"browser_vs_reference": [{"node": "package", "view": "v0", "psnr": 41.5}, {"view": "v1", "psnr": 38.0}]}
    out = report.plot_browser(table, tmp_path / "w.png")
    assert out == tmp_path / "w.png"
    w, h = _check_png(out)
    assert w > 100 and h > 100
    assert report.plot_browser({"browser_vs_reference": None}, tmp_path / "n.png") is None
    assert not (tmp_path / "none.png").exists() and not (tmp_path / "n.png").exists()


def test_schedule_and_aggregate_are_pure():
    nodes = {"a": {"state": "done", "wall_s": 2.0, "outputs": "A", "inputs": []},
             "b": {"state": "cached", "wall_s": 50.0, "outputs": "B", "inputs": ["A"]},
             "c": {"state": "done", "wall_s": 3.0, "outputs": "C", "inputs": ["A", "B"]},
             "d": {"state": "done", "wall_s": 1.0, "outputs": "D", "inputs": ["A"], "started": 110.0, "ended": 111.5}}
    s = report.schedule(nodes, created=100.0)
    assert (s["b"]["start"], s["b"]["end"]) == (2.0, 2.0)  # a cache hit takes no time
    assert (s["c"]["start"], s["c"]["end"]) == (2.0, 5.0)
    assert s["d"] == {"start": 10.0, "end": 11.5, "measured": True}
    curves = {"x": [{"step": 1, "wall_s": 1.0, "psnr": 20.0, "psnr_pooled": 20.0, "eval_pixels": 100, "ssim": 0.5},
                    {"step": 2, "wall_s": 2.0, "psnr": 30.0, "psnr_pooled": 30.0, "eval_pixels": 100, "ssim": 0.7}],
              "y": [{"step": 2, "wall_s": 4.0, "psnr": 10.0, "psnr_pooled": 10.0, "eval_pixels": 300, "ssim": 0.1}]}
    (row,) = report.aggregate_curves(curves, {"x": 0.0, "y": 1.0})
    mse = (100 * 1e-3 + 300 * 1e-1) / 400
    assert row["psnr"] == pytest.approx(-10 * math.log10(mse)) and row["ssim"] == pytest.approx(0.4)
    assert (row["step"], row["wall_s"], row["sum_wall_s"], row["t_run"]) == (2, 4.0, 6.0, 5.0)
