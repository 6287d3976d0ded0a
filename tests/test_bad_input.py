"""docs/design.md §13 end to end: every bad input given to ``python -m orchestrator run`` is a one-line error
naming the file, key or value, a non-zero exit (2), and NOTHING written to the store.

How (orchestrator/dag.py, orchestrator/cli.py): a user's dataset is hashed without being stored,
checked by ingest's own validation (``dag.PREFLIGHT``) and stored only once it passed, all in the
cache-first pass, before Ray starts; bad input found later (a block grid finer than the cameras
support, found by partition after ingest stored the scene) rolls the run back
(``dag.discard_run``): its run record, the actions it computed and every object only they
referenced go, and a store the run created is removed again.

The datasets are tiny COLMAP folders (tests/conftest.py), damaged as tests/test_ingest.py does.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import World, aerial_world, write_capture, write_colmap
from orchestrator import cli
from orchestrator.dag import NodeRun, State, discard_run, tree_digest
from orchestrator.plan import Node
from orchestrator.store import Store

TINY = Path(__file__).parent / "configs" / "tiny.yaml"


def colmap_config(tmp_path: Path, src: Path, **sections) -> Path:
    data = yaml.safe_load(TINY.read_text())
    data["source"] = {"kind": "colmap", "path": str(src)}
    data["store"] = {"url": str(tmp_path / "store")}
    data["partition"] = {"grid": [2, 1], "min_cameras": 2, "min_block_pixels": 2.0}
    for k, v in sections.items():
        if isinstance(v, dict):
            data.setdefault(k, {}).update(v)
        else:
            data[k] = v
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def snapshot(root: Path) -> dict[str, str]:
    """Every file of a store (but the disposable cache) with its content hash."""
    if not root.exists():
        return {}
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and rel.parts[0] != "cache":
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run_inprocess(cfg: Path, capsys) -> tuple[int, str, str]:
    rc = cli.main(["run", str(cfg)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_error_line(err: str, *needles: str, only_line: bool = True) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1, err
    if only_line:
        assert len(lines) == 1, err
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


# -------------------------------------------------------------------------------- the catalogue

def _damage(kind: str, cap) -> tuple[str, str]:
    """Damage a capture as tests/test_ingest.py does; (file the error names, what it says)."""
    from test_ingest import _break

    if kind == "truncated model":
        f = cap.path / "sparse" / "images.bin"
        f.write_bytes(f.read_bytes()[:40])
        return "sparse: ", "cannot read the COLMAP model"  # ingest names the model folder
    if kind == "non-finite pixels":
        import OpenImageIO as oiio

        name = cap.world.names[4]
        exr = name.replace(".png", ".exr")
        px = np.full((24, 32, 3), 0.5, np.float32)
        px[3, 4, 1] = np.nan
        out = oiio.ImageOutput.create(str(cap.path / "images" / exr))
        out.open(str(cap.path / "images" / exr), oiio.ImageSpec(32, 24, 3, "float"))
        out.write_image(px)
        out.close()
        (cap.path / "images" / name).unlink()
        w = cap.world
        names = [exr if n == name else n for n in w.names]
        shutil.rmtree(cap.path / "sparse")
        write_colmap(cap.path / "sparse", World(names, w.sizes, w.intr, w.R, w.C, w.points, w.rgb, w.camera_ids))
        return exr, "non-finite pixel"
    says = {"missing image": "not found", "truncated image": "truncated", "unreadable image": "cannot read image",
            "wrong size": "expects 32x24", "nan pose": "non-finite", "nan pose text": "non-finite",
            "empty model": "min_images", "cameras on a line": "line"}[kind]
    return _break(kind, cap), says


DATASET_CASES = ["missing image", "unreadable image", "truncated image", "truncated model", "wrong size",
                 "nan pose", "nan pose text", "non-finite pixels", "empty model", "cameras on a line"]


@pytest.mark.parametrize("kind", DATASET_CASES)
def test_bad_dataset_is_one_line_and_writes_nothing(kind, tmp_path, capsys):
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    needle, says = _damage(kind, cap)
    cfg = colmap_config(tmp_path, cap.path)
    rc, out, err = run_inprocess(cfg, capsys)
    assert rc == 2, out + err
    one_error_line(err, "error: ingest: ", needle, says)
    assert not (tmp_path / "store").exists(), "a bad dataset must not create or fill the store"
    assert "(cache)" in out, "refused before Ray was started"


@pytest.mark.parametrize("text, needle", [
    ({"train": {"stepz": 10}}, "train.stepz: unknown key"),
    ({"partition": {"grid": [2, "two"]}}, "partition.grid: expected tuple[int, int] | None, got [2, 'two']"),
    ({"source": {"kind": "colmp", "path": "x"}}, "source.kind: expected one of"),
    ({"resources": {"train_block": {"num_gpu": 1}}}, "resources.train_block.num_gpu: unknown key"),
    ({"bake": {"alpha_threshold": "high"}}, "bake.alpha_threshold: expected a number"),
])
def test_bad_config_keys_and_values(text, needle, tmp_path, capsys):
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    cfg = colmap_config(tmp_path, cap.path, **text)
    if "source" in text:  # replace, not merge
        data = yaml.safe_load(cfg.read_text())
        data["source"] = text["source"]
        cfg.write_text(yaml.safe_dump(data))
    rc, _, err = run_inprocess(cfg, capsys)
    assert rc == 2
    one_error_line(err, str(cfg), needle)
    assert not (tmp_path / "store").exists()


def test_missing_dataset_folder(tmp_path, capsys):
    cfg = colmap_config(tmp_path, tmp_path / "nowhere")
    rc, _, err = run_inprocess(cfg, capsys)
    assert rc == 2
    one_error_line(err, "nowhere")
    assert not (tmp_path / "store").exists()


def test_bad_input_leaves_an_existing_store_untouched(tmp_path, capsys):
    """The store already holds an earlier run and the very images of this dataset: a bad run
    changes no byte of it (not even its own run record remains)."""
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    store = Store(tmp_path / "store")
    digest = store.put_tree(cap.path / "images")
    store.begin_run("earlier", {})
    store.update_run("earlier", {"ingest": {"state": "done", "inputs": [digest]}})
    store.finish_run("earlier", "succeeded")
    before = snapshot(tmp_path / "store")
    _damage("wrong size", cap)
    rc, _, err = run_inprocess(colmap_config(tmp_path, cap.path), capsys)
    assert rc == 2
    one_error_line(err, "expects 32x24")
    assert snapshot(tmp_path / "store") == before


def test_the_real_entrypoint(tmp_path):
    """The same through ``python -m orchestrator run`` in a fresh interpreter."""
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    needle, says = _damage("truncated image", cap)
    cfg = colmap_config(tmp_path, cap.path)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(cfg)], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    one_error_line(proc.stderr, needle, says)
    assert not (tmp_path / "store").exists()


@pytest.mark.slow
@pytest.mark.ray
def test_grid_finer_than_the_cameras_support_rolls_back(tmp_path):
    """Found by partition, after ingest stored the scene (on Ray): the run is rolled back. The
    store held an earlier run sharing objects with this one (the dataset's images): kept."""
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    store = Store(tmp_path / "store")
    digest = store.put_tree(cap.path / "images")
    store.begin_run("earlier", {})
    store.update_run("earlier", {"x": {"state": "done", "inputs": [digest]}})
    store.finish_run("earlier", "succeeded")
    before = snapshot(tmp_path / "store")
    cfg = colmap_config(tmp_path, cap.path, partition={"grid": [48, 48], "min_cameras": 1,
                                                       "min_block_pixels": 16.0})
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(cfg)], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=600)
    assert proc.returncode == 2, (proc.stdout + proc.stderr)[-3000:]
    one_error_line(proc.stderr, "error: partition: ", "finer than the cameras can support", only_line=False)
    assert "rolled back" in proc.stdout
    assert snapshot(tmp_path / "store") == before
    assert not (tmp_path / "store" / "cache" / "trees").exists() or not any(
        (tmp_path / "store" / "cache" / "trees").iterdir())


# ------------------------------------------------------------------------------ the mechanisms

def test_tree_digest_is_put_tree_without_writing(tmp_path):
    src = tmp_path / "d"
    (src / "a" / "b").mkdir(parents=True)
    (src / "empty").mkdir()
    (src / "a" / "x.bin").write_bytes(os.urandom(3 << 20))
    (src / "a" / "b" / "y.txt").write_text("y")
    (src / "run.sh").write_text("#!/bin/sh\n")
    (src / "run.sh").chmod(0o755)
    d = tree_digest(src)
    assert not (tmp_path / "store").exists()
    assert Store(tmp_path / "store").put_tree(src) == d
    (src / "link").symlink_to(src / "run.sh")
    from workers.common import BadInput

    with pytest.raises(BadInput, match="link is not a regular file"):
        tree_digest(src)


def _tree(store: Store, tmp: Path, files: dict[str, bytes]) -> str:
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for k, v in files.items():
        (tmp / k).write_bytes(v)
    return store.put_tree(tmp)


def test_discard_run_removes_only_what_only_it_referenced(tmp_path):
    from orchestrator.config import Resources

    store = Store(tmp_path / "store")
    t0 = _tree(store, tmp_path / "t", {"a": b"A", "b": b"B"})
    store.begin_run("r0", {})
    store.update_run("r0", {"n": {"state": "done", "outputs": t0}})
    keep = snapshot(tmp_path / "store")
    store.begin_run("r1", {})
    ext = _tree(store, tmp_path / "t", {"a": b"A", "d": b"D"})
    t1 = _tree(store, tmp_path / "t", {"b": b"B", "c": b"C"})
    k1, k2 = "1" * 64, "2" * 64
    store.put_action(k1, t1, metrics={})
    ck = _tree(store, tmp_path / "t", {"state": b"S"})
    store.checkpointer(k2).save(5, tmp_path / "t")
    store.materialize(t1)
    node = Node("x", "ingest", None, {}, Resources())
    runs = {"x": NodeRun(node, State.DONE, key=k1, digest=t1),
            "y": NodeRun(Node("y", "train_block", None, {}, Resources()), State.FAILED, key=k2)}
    store.update_run("r1", {"x": {"state": "done", "key": k1, "outputs": t1, "inputs": [ext]}})
    discard_run(store, "r1", runs, {"x": {"source": ext}})
    assert snapshot(tmp_path / "store") == keep
    assert store.get_action(k1) is None and not store.checkpointer(k2).steps()
    assert not store.has(ck) and store.has(t0)
    assert not (store.cache_dir / "trees" / t1).exists()
    assert [r["run_id"] for r in store.list_runs()] == ["r0"]


# ------------------------------------ names outside the dataset, non-rotations, image headers, model structure

def _refused(tmp_path: Path, cfg: Path, capsys, *needles: str) -> str:
    """The run is refused by ingest's preflight in the cache pass (before Ray) with one line
    holding every needle, and no store is created (not even its cache)."""
    rc, out, err = run_inprocess(cfg, capsys)
    assert rc == 2, out + err
    line = one_error_line(err, "error: ingest: ", *needles)
    assert not (tmp_path / "store").exists(), "a bad dataset must not create or fill the store"
    assert "(cache)" in out, "refused before Ray was started"
    return line


def _transforms_config(tmp_path: Path, src: Path) -> Path:
    cfg = colmap_config(tmp_path, src)
    data = yaml.safe_load(cfg.read_text())
    data["source"] = {"kind": "transforms", "path": str(src)}
    cfg.write_text(yaml.safe_dump(data))
    return cfg


@pytest.mark.parametrize("how", ["absolute", "dotdot"])
def test_image_name_outside_the_dataset_is_refused(how, tmp_path, capsys):
    """D7: an image named /abs/x.png or ../../x.png in the model would be read from outside the
    dataset (not part of its hash; '..' then fails inside the store cache, leaving files behind)."""
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    w = cap.world
    outside = tmp_path / "outside" / "x.png"
    outside.parent.mkdir()
    shutil.copyfile(cap.path / "images" / w.names[2], outside)
    name = str(outside) if how == "absolute" else "../../outside/x.png"  # src/images/../../ = tmp_path
    names = [name if i == 2 else n for i, n in enumerate(w.names)]
    shutil.rmtree(cap.path / "sparse")
    write_colmap(cap.path / "sparse", World(names, w.sizes, w.intr, w.R, w.C, w.points, w.rgb, w.camera_ids))
    _refused(tmp_path, colmap_config(tmp_path, cap.path), capsys, "images.bin", repr(name),
             "must be a relative path inside")


@pytest.mark.parametrize("damage, det", [("singular", "0"), ("scaled", "27")])
def test_transforms_pose_that_is_not_a_rotation_is_refused(damage, det, tmp_path, capsys):
    """D8: a singular (det 0) or scaled (det 27) camera rotation in transforms.json."""
    import json

    cap = write_capture(tmp_path / "src", aerial_world(seed=0), fmt="nerfstudio")
    path = cap.path / "transforms.json"
    meta = json.loads(path.read_text())
    T = np.array(meta["frames"][3]["transform_matrix"])
    if damage == "singular":
        T[:3, 2] = 0.0
    else:
        T[:3, :3] *= 3.0
    meta["frames"][3]["transform_matrix"] = T.tolist()
    path.write_text(json.dumps(meta))
    _refused(tmp_path, _transforms_config(tmp_path, cap.path), capsys, "transforms.json", "frames[3]",
             cap.world.names[3], f"determinant {det} ", "expected an orthonormal rotation")


def _claim_size(png: Path, width: int, height: int) -> None:
    """Make a PNG's header claim width x height (IHDR patched, its CRC redone) while the file stays
    ~1 MB (a private ancillary chunk; OpenImageIO itself refuses 1 GB claimed by a 2 KB file)."""
    import struct
    import zlib

    data = bytearray(png.read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    pad = bytes(1 << 20)
    chunk = struct.pack(">I", len(pad)) + b"prVt" + pad + struct.pack(">I", zlib.crc32(b"prVt" + pad))
    png.write_bytes(bytes(data[:33]) + chunk + bytes(data[33:]))


def test_huge_image_is_refused_from_its_header(tmp_path, capsys):
    """D3: a 1 MB PNG claiming 20000x20000 (10 GB decoded) is compared with the intrinsics from its
    header: the size error comes before any decode (a decode would fail as truncated instead)."""
    import time

    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    name = cap.world.names[2]
    _claim_size(cap.path / "images" / name, 20000, 20000)
    t0 = time.perf_counter()
    _refused(tmp_path, colmap_config(tmp_path, cap.path), capsys, name, "image is 20000x20000",
             "expects 32x24")
    assert time.perf_counter() - t0 < 30


@pytest.mark.parametrize("damage", ["random images.bin", "2^62 points"])
def test_colmap_binary_whose_counts_cannot_fit_is_refused(damage, tmp_path, capsys):
    """D6: random bytes as images.bin (pycolmap: IndexError unordered_map::at) and a points3D.bin
    claiming 2^62 points (pycolmap allocates until MemoryError) are refused from the file sizes."""
    import struct

    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    sparse = cap.path / "sparse"
    if damage == "random images.bin":
        f = sparse / "images.bin"
        f.write_bytes(np.random.default_rng(0).bytes(f.stat().st_size))
        needles = ["images.bin: claims", "images"]
    else:
        f = sparse / "points3D.bin"
        f.write_bytes(struct.pack("<Q", 1 << 62) + f.read_bytes()[8:])
        needles = [f"points3D.bin: claims {1 << 62} points"]
    _refused(tmp_path, colmap_config(tmp_path, cap.path), capsys, "sparse: cannot read the COLMAP model",
             *needles, "bytes follow the count")


# --------------------------------------------------- plan writes nothing of its own (D12, D1, D11)

def _finished_run(store: Store, tmp_path: Path, name: str) -> tuple[str, str]:
    """A succeeded run record of config ``name`` with one stored output, as ``run`` leaves it."""
    from orchestrator.hashing import stage_key

    folder = tmp_path / "finished-out"
    folder.mkdir()
    (folder / "scene.bin").write_bytes(b"a finished scene")
    tree = store.put_tree(folder)
    key = stage_key("package", 1, {}, {"x": tree})
    store.put_action(key, tree)
    run_id = f"{name}-20261216-000000-1"
    store.begin_run(run_id, {"name": name})
    store.update_run(run_id, {"package": {"state": "done", "key": key, "outputs": tree}})
    store.finish_run(run_id, "succeeded")
    return key, tree


@pytest.mark.parametrize("kind", ["wrong size", "grid too fine"])
def test_plan_on_bad_input_leaves_the_store_byte_identical(kind, tmp_path, capsys):
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    store = Store(tmp_path / "store")
    _finished_run(store, tmp_path, "tiny")
    before = snapshot(tmp_path / "store")
    if kind == "wrong size":
        _damage(kind, cap)
        cfg, says = colmap_config(tmp_path, cap.path), "expects 32x24"
    else:  # found by partition, after ingest computed the scene in-process
        cfg = colmap_config(tmp_path, cap.path, partition={"grid": [48, 48], "min_cameras": 1,
                                                           "min_block_pixels": 16.0})
        says = "finer than the cameras can support"
    rc = cli.main(["plan", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 2
    one_error_line(err, says)
    assert snapshot(tmp_path / "store") == before  # no plan record, no claim files, no objects


def test_plans_leave_no_record_and_gc_keeps_the_finished_run(tmp_path, capsys):
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    cfg = colmap_config(tmp_path, cap.path, name="tiny")
    store = Store(tmp_path / "store")
    key, tree = _finished_run(store, tmp_path, "tiny")
    for _ in range(5):
        assert cli.main(["plan", str(cfg)]) == 0
    assert [r["run_id"] for r in store.list_runs()] == ["tiny-20261216-000000-1"]
    assert cli.main(["gc", str(cfg), "--grace-s", "0"]) == 0
    capsys.readouterr()
    assert store.get_action(key) is not None
    store.materialize(tree, tmp_path / "after-gc")


def test_a_plan_taken_over_by_a_concurrent_one_waits_for_its_result(tmp_path, capsys, monkeypatch):
    """Deterministic D11: while this plan's ingest runs, another plan claims the same node and
    finishes it; this one is fenced, waits for that action and succeeds (no 'Fenced' error)."""
    from orchestrator import dag
    from workers import ingest

    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    cfg = colmap_config(tmp_path, cap.path)
    captured, real_execute, real_run = {}, dag.execute, ingest.run

    def spy_execute(*args):
        captured.setdefault(args[1], args)
        return real_execute(*args)

    def run_taken_over(recipe, inputs, out, ckpt=None):
        if "other" not in captured:
            captured["other"] = True
            real_execute(*captured["ingest"])  # the concurrent plan claims the node and finishes it
        return real_run(recipe, inputs, out, ckpt=ckpt)

    monkeypatch.setattr(dag, "execute", spy_execute)
    monkeypatch.setattr(ingest, "run", run_taken_over)
    rc = cli.main(["plan", str(cfg)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "Fenced" not in out + err and "took over" not in out + err
    assert Store(tmp_path / "store").list_runs() == []


def test_concurrent_plans_on_one_store_all_succeed(tmp_path):
    cap = write_capture(tmp_path / "src", aerial_world(seed=0))
    cfg = colmap_config(tmp_path, cap.path)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    procs = [subprocess.Popen([sys.executable, "-m", "orchestrator", "plan", str(cfg)], cwd=tmp_path,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(3)]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [e[-2000:] for _, e in results]
    assert Store(tmp_path / "store").list_runs() == []


# ------------------------------- configs that expand, hide or break: aliases, duplicates, names, store

def _laughs(levels: int = 9) -> str:
    """A "billion laughs" inside ``ingest.eval_names[0]``: 9 nested aliases of 9 make 9^9 strings
    (~620 bytes of YAML; expanded by the old error message's repr past 2 GB)."""
    rows = ['&l0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    rows += [f"&l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "ingest:\n  eval_names:\n  - [" + ", ".join(rows) + f", *l{levels - 1}]\n"


def test_yaml_aliases_are_refused_before_they_expand(tmp_path):
    """D4: anchors and aliases are refused by the loader (file and line); in a fresh interpreter,
    since a regression would eat gigabytes."""
    from workers import ingest
    from workers.common import BadInput, load_recipe

    cfg = tmp_path / "laughs.yaml"
    cfg.write_text(_laughs() + f"store:\n  url: {tmp_path / 'store'}\n")
    assert len(_laughs()) < 700
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(cfg)], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    one_error_line(proc.stderr, str(cfg), "line 3: YAML anchor &l0 is not allowed")
    assert not (tmp_path / "store").exists()
    with pytest.raises(BadInput, match="anchor &l0 is not allowed"):  # a stage CLI's --recipe too
        load_recipe(ingest.Recipe, cfg, section="ingest")


def test_error_lines_bound_the_values_they_quote(tmp_path, capsys):
    """D4: a huge value in a typed field is quoted in at most ~80 characters."""
    cfg = colmap_config(tmp_path, tmp_path / "nowhere", ingest={"eval_names": [list(range(20_000))]})
    rc, _, err = run_inprocess(cfg, capsys)
    assert rc == 2
    line = one_error_line(err, "ingest.eval_names[0]: expected a string, got [0, 1, 2")
    assert len(line) < len(str(cfg)) + 160, line
    assert not (tmp_path / "store").exists()


def _dup_train(tmp_path: Path) -> tuple[Path, str]:
    cfg = colmap_config(tmp_path, tmp_path / "nowhere")
    text = "train: {steps: 0}\n" + cfg.read_text()
    cfg.write_text(text)
    later = text.splitlines().index("train:") + 1
    return cfg, f"duplicate key 'train' at lines 1 and {later}"


def _non_utf8(tmp_path: Path) -> tuple[Path, str]:
    cfg = colmap_config(tmp_path, tmp_path / "nowhere")
    cfg.write_bytes(cfg.read_bytes() + "# caf\xe9\n".encode("latin-1"))
    return cfg, "config is not UTF-8 text (byte"


def _empty(tmp_path: Path) -> tuple[Path, str]:
    cfg = tmp_path / "run.yaml"
    cfg.write_text("# nothing yet\n")
    return cfg, "empty config"


def _store_is_a_file(tmp_path: Path) -> tuple[Path, str]:
    (tmp_path / "afile").write_text("x")
    return colmap_config(tmp_path, tmp_path / "nowhere", store={"url": str(tmp_path / "afile")}), \
        f"store.url: {tmp_path / 'afile'} is a file, expected a folder"


def _section(**sections):
    return lambda tmp_path: colmap_config(tmp_path, tmp_path / "nowhere", **sections)


@pytest.mark.parametrize("make, needle", [
    (_dup_train, None),
    (_non_utf8, None),
    (_empty, None),
    (_store_is_a_file, None),
    (_section(ray={"num_cpus": -4}), "ray: num_cpus: expected at least 1 (or unset: all), got -4"),
    (_section(ray={"num_gpus": -1}), "ray: num_gpus: expected at least 0 (or unset: detected), got -1"),
    (_section(store={"keep_runs": -3}), "store: keep_runs: expected at least 0, got -3"),
    (_section(resources={"bake": {"num_gpus": -1}}), "resources.bake: num_gpus: expected at least 0, got -1.0"),
    (_section(name="../../evil"), "name: expected letters, digits, '.', '_' or '-'"),
    (_section(name="my run"), "got 'my run'"),
    (_section(store={"url": "nosuch://x"}), "store.url: unknown protocol 'nosuch'"),
    (_section(partition={"grid": [1000, 1000], "min_cameras": 2}),
     "partition.grid: expected at most 100000 blocks"),
], ids=["duplicate key", "non-utf8", "empty", "store is a file", "ray cpus", "ray gpus", "keep_runs",
        "task gpus", "name ..", "name space", "unknown protocol", "grid 1000x1000"])
def test_config_refused_at_load(make, needle, tmp_path, capsys):
    """D9/D10: each is one line naming the file, key or value, exit 2, before any store exists."""
    made = make(tmp_path)
    cfg, needle = made if isinstance(made, tuple) else (made, needle)
    rc, out, err = run_inprocess(cfg, capsys)
    assert rc == 2, out + err
    one_error_line(err, f"error: {cfg}: ", needle)
    assert not (tmp_path / "store").exists() and not (tmp_path / ".store").exists()
    assert not (tmp_path / "scenes").exists()


def _earlier_store(tmp_path: Path) -> dict[str, str]:
    store = Store(tmp_path / "store")
    store.begin_run("earlier", {})
    store.finish_run("earlier", "succeeded")
    return snapshot(tmp_path / "store")


@pytest.mark.parametrize("argv, needle", [
    (["status", "--last", "0"], "--last: expected an integer >= 1, got 0"),
    (["verify", "--sample", "-1"], "--sample: expected an integer >= 1, got -1"),
])
def test_status_and_verify_counts(argv, needle, tmp_path, capsys):
    """D9/D10: ``status --last 0`` listed every run; ``verify --sample -1`` raised."""
    before = _earlier_store(tmp_path)
    cfg = colmap_config(tmp_path, tmp_path / "nowhere")
    assert cli.main([argv[0], str(cfg), *argv[1:]]) == 2
    one_error_line(capsys.readouterr().err, needle)
    assert snapshot(tmp_path / "store") == before


@pytest.mark.parametrize("name, rc", [("ENOSPC", 1), ("EROFS", 2)])
def test_full_or_read_only_disk_is_one_line_naming_the_store(name, rc, tmp_path, capsys, monkeypatch):
    """D9: every store write fails (a full disk: a machine error, exit 1; a read-only mount: the
    path given is wrong, exit 2): one line naming the store, the store unchanged."""
    import errno

    from orchestrator.store import backends

    code = getattr(errno, name)
    before = _earlier_store(tmp_path)

    def no_space(self):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(backends.LocalIO, "new_temp", no_space)
    cfg = colmap_config(tmp_path, tmp_path / "nowhere")
    got, out, err = run_inprocess(cfg, capsys)
    assert got == rc, out + err
    one_error_line(err, f"error: store {tmp_path / 'store'}: {os.strerror(code)}")
    assert snapshot(tmp_path / "store") == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_store_folder(tmp_path, capsys):
    before = _earlier_store(tmp_path)
    for p in [tmp_path / "store", *(tmp_path / "store").rglob("*")]:
        if p.is_dir():
            p.chmod(0o555)
    try:
        rc, out, err = run_inprocess(colmap_config(tmp_path, tmp_path / "nowhere"), capsys)
    finally:
        for p in [tmp_path / "store", *(tmp_path / "store").rglob("*")]:
            if p.is_dir():
                p.chmod(0o755)
    assert rc == 2, out + err
    one_error_line(err, str(tmp_path / "store"), "Permission denied")
    assert snapshot(tmp_path / "store") == before


def test_unreachable_store_is_one_line(tmp_path, capsys):
    """D9: an fsspec store nobody answers for (a closed local port) is one line, not a traceback."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"ftp://127.0.0.1:{port}/store"
    rc, out, err = run_inprocess(colmap_config(tmp_path, tmp_path / "nowhere", store={"url": url}), capsys)
    assert rc == 1, out + err
    one_error_line(err, f"error: store {url}: ", "refused")


def test_plan_without_the_dataset_schedules_a_300x300_grid(tmp_path, capsys):
    """D5: the cost-model path (dataset missing) on 90,000 blocks (~240,000 nodes) plans in
    seconds: the scheduler no longer rescans every waiting task at each start."""
    cfg = colmap_config(tmp_path, tmp_path / "nowhere", partition={"grid": [300, 300], "min_cameras": 2})
    assert cli.main(["plan", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "train_block[L0_299_299]" in out and "N=24  whole graph" in out
    assert not (tmp_path / "store").exists()
