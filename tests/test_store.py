"""The content-addressed store: crash safety, corruption handling, concurrency, gc, verify, trees,
checkpoints and the fsspec (memory://) backend."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from orchestrator.hashing import hash_bytes, stage_key
from orchestrator.store import (CorruptObject, MissingObject, Roots, Store, StoreError,
                                StoreNotShared, Tree, TreeEntry)

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------- helpers

def objects(store: Store) -> dict[str, int]:
    """{digest: size} of every visible object."""
    return {rel.rsplit("/", 1)[-1]: store._io.size(rel) for rel in store._io.walk_files("objects")}


def obj_path(store: Store, digest: str) -> Path:
    return Path(store._io.abs(store._obj(digest)))


def flip_byte(path: Path, offset: int = 0) -> None:
    os.chmod(path, 0o644)  # objects are read-only (root ignores that; others do not)
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def age_everything(root: Path, seconds: float) -> None:
    t = time.time() - seconds
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + dirnames:
            os.utime(os.path.join(dirpath, name), (t, t), follow_symlinks=False)


def make_folder(path: Path, files: dict[str, bytes], exec_files=(), empty_dirs=()) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        p = path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
        if rel in exec_files:
            p.chmod(0o755)
    for d in empty_dirs:
        (path / d).mkdir(parents=True, exist_ok=True)
    return path


def read_folder(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def key_of(name: str) -> str:
    return stage_key(name, 1, {}, {})


def child(code: str, *args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.fixture
def store(tmp_path) -> Store:
    return Store(tmp_path / "store")


# ------------------------------------------------------------------------------------ crash safety

SLOW_WRITER = """
    import io, sys, time
    from orchestrator.store import Store
    store = Store(sys.argv[1])
    small = store.put_bytes(b"a small object that completes")

    class Slow(io.RawIOBase):      # an endless, slow stream: the kill always lands mid-write
        def readable(self):
            return True
        def read(self, n=-1):
            time.sleep(0.002)
            return b"x" * 65536

    print("ready", flush=True)
    big = store.put_stream(Slow())
    tree = store.put_bytes(b"never reached")
    store.put_action(sys.argv[2], tree)
"""


def test_sigkill_mid_write_leaves_no_partial_object_and_no_action(store):
    key = key_of("killed")
    proc = child(SLOW_WRITER, store._io.root, key)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        tmp = Path(store._io.root) / "tmp"
        deadline = time.time() + 30
        while time.time() < deadline:  # wait until the big stream is well under way
            parts = [p for p in tmp.iterdir() if p.stat().st_size > (1 << 20)]
            if parts:
                break
            time.sleep(0.02)
        assert parts, "writer never started streaming"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stderr.close()

    visible = objects(store)
    assert visible == {hash_bytes(b"a small object that completes"): 29}  # only the finished one
    assert store.get_action(key) is None
    assert list(store._io.walk_files("actions")) == []
    assert store.verify().ok
    leftovers = list(store._io.walk_files("tmp"))
    assert len(leftovers) == 1 and leftovers[0].endswith(".part")  # a crash leaves only temp files
    assert store.gc(grace_s=3600).deleted_tmp == 0  # a young temp may belong to a live writer
    assert store.gc(grace_s=0).deleted_tmp == 1
    assert list(store._io.walk_files("tmp")) == []


LOOPING_STAGE = """
    import os, sys
    from pathlib import Path
    from orchestrator.hashing import stage_key
    from orchestrator.store import Store
    store = Store(sys.argv[1])
    work = Path(sys.argv[2])
    i = 0
    while True:                    # a stage that completes over and over until it is killed
        out = work / f"out{i}"
        (out / "sub").mkdir(parents=True)
        (out / "sub" / "model.bin").write_bytes(os.urandom(300_000))
        (out / "log.jsonl").write_text(f"step {i}\\n")
        tree = store.put_tree(out)
        store.put_action(stage_key("loop", 1, {"i": i}, {}), tree, metrics={"i": i})
        print(i, flush=True)
        i += 1
"""


def test_sigkill_between_writes_never_exposes_a_broken_action(store, tmp_path):
    proc = child(LOOPING_STAGE, store._io.root, str(tmp_path / "work"))
    try:
        for _ in range(3):  # let a few actions complete, then kill at an arbitrary point
            assert proc.stdout.readline(), proc.stderr.read()
        time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    keys = [rel.rsplit("/", 1)[-1].removesuffix(".json") for rel in store._io.walk_files("actions")]
    assert len(keys) >= 3
    for key in keys:
        rec = store.get_action(key)
        assert rec is not None
        folder = store.materialize(rec["outputs"])
        assert (folder / "log.jsonl").read_text() == f"step {rec['metrics']['i']}\n"
    assert store.verify().ok


# -------------------------------------------------------------------------------------- corruption

def test_flipped_byte_detected_on_read_quarantined_and_action_misses(store, tmp_path):
    folder = make_folder(tmp_path / "out", {"a.bin": os.urandom(5000), "b.txt": b"keep me"})
    tree = store.put_tree(folder)
    key = key_of("flip")
    store.put_action(key, tree, metrics={"psnr": 30.0}, wall_s=1.5, ray_task_id="t1")
    victim = store.open_tree(tree).files["a.bin"].digest
    flip_byte(obj_path(store, victim), 1234)

    # the cheap check (existence + size) cannot see a same-size flip; the full read does
    assert store.get_action(key) is not None
    with pytest.raises(CorruptObject, match=victim) as err:
        store.materialize(tree, tmp_path / "dest")
    assert err.value.digest == victim
    assert not (tmp_path / "dest").exists() or not any((tmp_path / "dest").iterdir())
    assert not store.has(victim)
    assert [p.name.split(".")[0] for p in (Path(store._io.root) / "quarantine").iterdir()] == [victim]
    assert store.get_action(key) is None  # so the stage reruns

    # the rerun writes the object again ("existing wins" cannot keep the bad copy) and heals it
    assert store.put_tree(folder) == tree
    assert store.get_action(key) is not None
    assert read_folder(store.materialize(tree)) == read_folder(folder)


def test_corrupt_blob_raises_on_get_bytes(store):
    d = store.put_bytes(b"payload" * 100)
    flip_byte(obj_path(store, d), 3)
    with pytest.raises(CorruptObject, match=d):
        store.get_bytes(d)
    with pytest.raises(MissingObject, match=d):
        store.get_bytes(d)  # it was quarantined


def test_truncated_or_corrupt_manifest_makes_action_miss(store, tmp_path):
    folder = make_folder(tmp_path / "out", {"x": b"12345678", "y": b"abc"})
    tree = store.put_tree(folder)
    key = key_of("trunc")
    store.put_action(key, tree)
    x = store.open_tree(tree).files["x"].digest
    p = obj_path(store, x)
    os.chmod(p, 0o644)
    p.write_bytes(b"1234")  # wrong size: seen without reading
    assert store.get_action(key) is None
    assert not store.has(x)

    store.put_tree(folder)
    assert store.get_action(key) is not None
    flip_byte(obj_path(store, tree), 5)  # the manifest itself is hashed by the cheap check
    assert store.get_action(key) is None
    assert not store.has(tree)


def test_put_action_refuses_missing_objects(store):
    ghost = hash_bytes(b"never stored")
    manifest = store.put_bytes(Tree({"f": TreeEntry(ghost, 12)}).manifest())
    with pytest.raises(MissingObject, match=ghost):
        store.put_action(key_of("ghost"), manifest)
    assert list(store._io.walk_files("actions")) == []
    with pytest.raises(MissingObject):
        store.put_action(key_of("ghost"), hash_bytes(b"no manifest"))


# -------------------------------------------------------------------------------------- concurrency

CONCURRENT_WRITER = """
    import sys, time
    from pathlib import Path
    from orchestrator.store import Store
    store = Store(sys.argv[1])
    go = Path(sys.argv[3])
    while not go.exists():
        time.sleep(0.005)
    digests = set()
    for _ in range(4):
        tree = store.put_tree(sys.argv[2])
        digests.add(tree)
        digests.add(store.put_bytes(b"shared blob" * 1000))
        store.materialize(tree)
    print(" ".join(sorted(digests)), flush=True)
"""


def test_concurrent_writers_of_the_same_trees_corrupt_nothing(store, tmp_path):
    files = {f"d{i % 3}/f{i}.bin": os.urandom(20_000 if i % 5 else 600_000) for i in range(24)}
    files["dup1"] = files["dup2"] = b"same content"
    folder = make_folder(tmp_path / "src", files, empty_dirs=["empty/inner"])
    go = tmp_path / "go"
    procs = [child(CONCURRENT_WRITER, store._io.root, str(folder), str(go)) for _ in range(2)]
    time.sleep(0.3)
    go.touch()
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        outs.append(out.split())
    assert outs[0] == outs[1]
    report = store.verify()
    assert report.ok and report.checked == len(set(files.values())) + 2  # + manifest + blob
    assert list(store._io.walk_files("tmp")) == []
    tree = store.put_tree(folder)
    assert tree in outs[0]
    assert read_folder(store.materialize(tree)) == read_folder(folder)
    assert list((store.cache_dir / "trees").iterdir()) == [store.cache_dir / "trees" / tree]


# ----------------------------------------------------------------------------------------------- gc

def _stage_run(store, tmp_path, run_id, content: bytes, state="succeeded"):
    folder = make_folder(tmp_path / f"out-{run_id}", {"common.txt": b"shared by every run",
                                                      "own.bin": content})
    tree = store.put_tree(folder)
    key = stage_key("train_block", 1, {"run": run_id}, {})
    store.put_action(key, tree)
    store.begin_run(run_id, {"config": "demo.yaml"})
    store.update_run(run_id, {"train_block[0]": {"state": "done", "key": key, "outputs": tree}})
    if state != "running":
        store.finish_run(run_id, state)
    return key, tree


def test_gc_keeps_reachable_and_sweeps_unreachable_after_grace(store, tmp_path):
    live = {}
    live["r0"] = _stage_run(store, tmp_path, "r0", b"in progress", state="running")
    old_key, old_tree = _stage_run(store, tmp_path, "r1", b"old, unnamed")
    live["r2"] = _stage_run(store, tmp_path, "r2", b"named")
    live["r3"] = _stage_run(store, tmp_path, "r3", b"newest")
    store.name_run("paper", "r2")
    assert store.names() == {"paper": "r2"}
    assert [r["run_id"] for r in store.list_runs()] == ["r0", "r1", "r2", "r3"]
    old_own = store.open_tree(old_tree).files["own.bin"].digest
    store.materialize(old_tree)  # a cache folder that becomes unreachable

    orphan_blob = store.put_bytes(b"referenced by nothing")
    orphan_key = key_of("orphan")
    orphan_tree = store.put_tree(make_folder(tmp_path / "orphan", {"o": b"orphan output"}))
    store.put_action(orphan_key, orphan_tree)
    run_ckpt = store.checkpointer(live["r0"][0])
    run_ckpt.save(10, make_folder(tmp_path / "ck-live", {"state.bin": b"live checkpoint"}))
    dead_ckpt = store.checkpointer(orphan_key)
    dead_ckpt.save(5, make_folder(tmp_path / "ck-dead", {"state.bin": b"dead checkpoint"}))
    (Path(store._io.root) / "tmp" / "crashed.part").write_bytes(b"partial")

    age_everything(Path(store._io.root), 10 * 24 * 3600)
    young = store.put_bytes(b"written a moment ago by a writer that has not recorded it yet")

    dry = store.gc(Roots(keep_last=1), grace_s=3600, dry_run=True)
    assert dry.deleted_objects > 0 and store.has(orphan_blob)  # dry run deletes nothing

    report = store.gc(Roots(keep_last=1), grace_s=3600)
    assert report.root_runs == ["r0", "r2", "r3"]
    assert report.deleted_actions == 2 and report.deleted_checkpoints == 1
    assert report.deleted_tmp == 1 and report.deleted_cache == 1
    for key, tree in live.values():
        assert store.get_action(key) is not None
        store.materialize(tree, tmp_path / f"check-{tree[:8]}")
    assert store.get_action(old_key) is None and store.get_action(orphan_key) is None
    assert not store.has(old_tree) and not store.has(old_own) and not store.has(orphan_blob)
    assert store.has(young)
    assert run_ckpt.latest() is not None and dead_ckpt.latest() is None
    assert store.verify().ok

    # naming nothing and keeping nothing: only what is younger than the grace period survives
    store.finish_run("r0", "failed")
    store.name_run("paper", None)
    report = store.gc(Roots(keep_last=0, named=False, in_progress=False), grace_s=0)
    assert objects(store) == {} and list(store._io.walk_files("actions")) == []


def test_a_run_whose_driver_died_is_closed_and_stops_pinning_checkpoints(store, tmp_path):
    """A driver killed mid-run leaves its record ``running``. On this host its pid is checked:
    the next run closes it as failed (interrupted), gc stops keeping its checkpoints alive (after
    the grace period), and a live run or another host's run is never judged dead."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    key = key_of("train_block[interrupted]")
    store.begin_run("crashed")
    rec = store.update_run("crashed", {"train_block[a]": {"state": "running", "key": key}})
    rec["pid"] = dead.pid
    store._io.write_atomic("runs/crashed.json", json.dumps(rec).encode())
    store.checkpointer(key, claim=True).save(3, make_folder(tmp_path / "ck", {"model.bin": b"step 3"}))
    store.begin_run("alive")                                  # this process: alive
    other = dict(rec, run_id="elsewhere", host="another-host")  # unknown: alive
    store._io.write_atomic("runs/elsewhere.json", json.dumps(other).encode())
    assert [store.driver_gone(store.get_run(r)) for r in ("crashed", "alive", "elsewhere")] == [True, False, False]

    report = store.gc(Roots(keep_last=0, named=False), grace_s=0)
    assert "crashed" not in report.root_runs and {"alive", "elsewhere"} <= set(report.root_runs)
    assert report.deleted_checkpoints == 0  # "elsewhere" names the same key: still pinned
    store._io.remove("runs/elsewhere.json")
    assert store.close_interrupted_runs() == ["crashed"]
    closed = store.get_run("crashed")
    assert closed["state"] == "failed" and closed["interrupted"] and closed["finished"]
    assert store.close_interrupted_runs() == []
    assert store.checkpointer(key).steps() == [3]  # a rerun resumes from it until gc's grace ends
    assert store.gc(Roots(keep_last=0, named=False), grace_s=0).deleted_checkpoints == 1


def test_gc_refuses_to_guess_with_an_unreadable_run_record(store):
    (Path(store._io.root) / "runs" / "broken.json").write_text("{not json")
    with pytest.raises(StoreError, match="broken"):
        store.gc(grace_s=0)
    assert store.list_runs() == []  # listing just skips it


# ------------------------------------------------------------------------------------------- verify

def test_verify_finds_and_quarantines_corruption(store):
    digests = [store.put_bytes(os.urandom(1000 + i)) for i in range(10)]
    flip_byte(obj_path(store, digests[2]))
    p = obj_path(store, digests[7])
    os.chmod(p, 0o644)
    p.write_bytes(b"short")
    stray = Path(store._io.root) / "objects" / "zz" / "not-a-digest"
    stray.parent.mkdir()
    stray.write_bytes(b"?")

    report = store.verify()
    assert sorted(report.bad) == sorted([digests[2], digests[7], "not-a-digest"])
    assert report.checked == 11 and report.broken_actions == []
    assert not store.has(digests[2]) and not store.has(digests[7]) and not stray.exists()
    assert len(list((Path(store._io.root) / "quarantine").iterdir())) == 3
    assert store.verify().ok and store.verify().checked == 8

    flip_byte(obj_path(store, digests[0]))
    sampled = store.verify(sample=3, seed=1)
    assert sampled.checked == 3 and sampled.broken_actions is None  # a sample skips the actions
    found = sampled.bad + [d for s in range(40) for d in store.verify(sample=2, seed=s).bad]
    assert found == [digests[0]] and not store.has(digests[0])  # random samples find it too


def test_verify_reports_actions_whose_objects_were_lost(store, tmp_path):
    tree = store.put_tree(make_folder(tmp_path / "o", {"f": b"data"}))
    key = key_of("lost")
    store.put_action(key, tree)
    flip_byte(obj_path(store, store.open_tree(tree).files["f"].digest))
    report = store.verify()
    assert len(report.bad) == 1 and report.broken_actions == [key]


# -------------------------------------------------------------------------------------------- trees

def test_tree_round_trip(store, tmp_path):
    files = {
        "a/b/c/deep.txt": b"deep",
        "a/empty.txt": b"",
        "binary.bin": bytes(range(256)) * 40 + os.urandom(1000),
        "run.sh": b"#!/bin/sh\necho hi\n",
        "dup/one": b"duplicate", "dup/two": b"duplicate",
        "ünïcode name.json": b'{"x": 1}',
    }
    src = make_folder(tmp_path / "src", files, exec_files=["run.sh"], empty_dirs=["nothing/here"])
    tree = store.put_tree(src)
    t = store.open_tree(tree)
    assert sorted(t.files) == sorted(files) and t.dirs == ("nothing/here",)
    assert t.files["run.sh"].exec and not t.files["binary.bin"].exec
    assert t.files["dup/one"].digest == t.files["dup/two"].digest
    assert len(objects(store)) == len(set(files.values())) + 1  # deduplicated, + manifest

    # same content elsewhere, other mtimes: same digest (names of the folder itself do not count)
    copy = make_folder(tmp_path / "elsewhere", files, exec_files=["run.sh"], empty_dirs=["nothing/here"])
    age_everything(copy, 1000)
    assert store.put_tree(copy) == tree

    out = store.materialize(tree, tmp_path / "dest")
    assert read_folder(out) == files and (out / "nothing" / "here").is_dir()
    assert os.stat(out / "run.sh").st_mode & stat.S_IXUSR
    assert not os.stat(out / "binary.bin").st_mode & (stat.S_IWUSR | stat.S_IXUSR)

    cached = store.materialize(tree)
    assert read_folder(cached) == files and not os.stat(cached).st_mode & stat.S_IWUSR
    for d in set(e.digest for e in t.files.values()):  # repeated materialization is free:
        os.unlink(obj_path(store, d))                  # it does not even read the objects
    assert store.materialize(tree) == cached
    with pytest.raises(MissingObject):
        store.materialize(tree, tmp_path / "dest2")


def test_put_tree_refuses_symlinks(store, tmp_path):
    src = make_folder(tmp_path / "src", {"real": b"x"})
    (src / "link").symlink_to(src / "real")
    with pytest.raises(StoreError, match="link"):
        store.put_tree(src)


def test_empty_tree_and_bad_manifest(store, tmp_path):
    empty = store.put_tree(make_folder(tmp_path / "empty", {}))
    assert store.open_tree(empty).files == {}
    assert list(store.materialize(empty).iterdir()) == []
    evil = store.put_bytes(b'{"cityweb.tree":1,"dirs":[],"files":{"../x":{"digest":"'
                           + hash_bytes(b"").encode() + b'","size":0}}}')
    with pytest.raises(StoreError, match="not a tree"):
        store.materialize(evil)
    with pytest.raises(StoreError, match="not a tree"):
        store.open_tree(store.put_bytes(b"plain bytes"))


# -------------------------------------------------------------------------------------- checkpoints

def test_checkpointer_save_latest_keep(store, tmp_path):
    key = key_of("train_block[3]")
    ck = store.checkpointer(key)
    assert ck.latest() is None
    for step in (100, 200, 300):
        ck.save(step, make_folder(tmp_path / f"s{step}", {"model.bin": b"weights %d" % step,
                                                          "opt/state": b"adam %d" % step}))
    assert ck.steps() == [200, 300]  # keeps the last two
    latest = ck.latest()
    assert read_folder(latest) == {"model.bin": b"weights 300", "opt/state": b"adam 300"}
    ck.save(300, latest)  # resaving a materialized (read-only) checkpoint works

    # a retry on another node (its own cache) resumes from the newest intact checkpoint
    other = Store(store._io.root, cache_dir=tmp_path / "node2-cache")
    newest = other.open_tree(_pointer_tree(other, key, 300))
    flip_byte(obj_path(other, newest.files["model.bin"].digest))
    fallback = other.checkpointer(key).latest()
    assert read_folder(fallback)["model.bin"] == b"weights 200"


def _pointer_tree(store, key, step):
    import json
    return json.loads(store._io.read_bytes(f"checkpoints/{key}/e000000_step_{step:012d}.json"))["tree"]


def test_checkpoint_fencing_stops_an_orphaned_attempt(store, tmp_path):
    """A retry claims the key while the first attempt lives on (its node was lost, not dead): the
    retry resumes from the orphan's progress, the orphan can no longer save, prune or record."""
    from orchestrator.store import Fenced

    key = key_of("train_block[fenced]")
    f = {n: make_folder(tmp_path / n, {"model.bin": n.encode()}) for n in ("a10", "a30", "b20", "b30", "b40")}
    first = store.checkpointer(key, claim=True)
    first.save(10, f["a10"])
    retry = store.checkpointer(key, claim=True)
    assert retry.epoch == first.epoch + 1
    assert read_folder(retry.latest()) == {"model.bin": b"a10"}
    retry.save(20, f["b20"])
    with pytest.raises(Fenced, match="took over"):
        first.save(30, f["a30"])
    with pytest.raises(Fenced):
        first.check()
    retry.check()
    assert retry.steps() == [10, 20] and read_folder(retry.latest()) == {"model.bin": b"b20"}
    retry.save(30, f["b30"])
    retry.save(40, f["b40"])
    assert retry.steps() == [30, 40]  # the retry prunes the orphan's pointers too
    # a later reader (no claim) sees the newest epoch's checkpoints; two racing claims of one
    # epoch are ordered by their tokens: exactly one of them is fenced
    assert read_folder(store.checkpointer(key).latest()) == {"model.bin": b"b40"}
    x, y = store.checkpointer(key, claim=True), store.checkpointer(key, claim=True)
    assert y.epoch == x.epoch + 1
    x.epoch, x.token = y.epoch, "0" * 32  # as if both had read the folder before either claimed
    with pytest.raises(Fenced):
        x.check()
    y.check()


def test_checkpointer_parts_and_at(store, tmp_path):
    """A group's workers (refine on Ray Train): each worker's part is a key of its own, claimed and
    fenced on its own; ``at`` reads one step. (The stage's checkpointer reaching the workers through
    Ray is tests/test_faults.py's refine test.)"""
    from orchestrator.hashing import hash_struct
    from orchestrator.store import Fenced

    key = key_of("refine[group]")
    stage = store.checkpointer(key, claim=True)
    w0, w1 = stage.part("worker-0-of-2"), stage.part("worker-1-of-2")
    assert w0.key == hash_struct(["CheckpointPart", key, "worker-0-of-2"]) and w0.key != w1.key != key
    for step in (2, 4):
        w0.save(step, make_folder(tmp_path / f"w0-{step}", {"s": b"w0 %d" % step}))
    w1.save(2, make_folder(tmp_path / "w1-2", {"s": b"w1 2"}))
    assert w0.steps() == [2, 4] and w1.steps() == [2] and stage.steps() == []
    assert read_folder(w0.at(2)) == {"s": b"w0 2"} and w1.at(4) is None
    retry = stage.part("worker-0-of-2")  # the group restarted: worker 0 claims its part again
    assert retry.steps() == [2, 4]
    with pytest.raises(Fenced):
        w0.save(6, make_folder(tmp_path / "w0-6", {"s": b"late"}))
    w1.save(4, make_folder(tmp_path / "w1-4", {"s": b"w1 4"}))  # worker 1's part is not fenced by it


def test_checkpointer_reads_pointers_without_an_epoch(store, tmp_path):
    """Pointers written before fencing (``step_N.json``) are epoch 0: read, resumed, pruned."""
    key = key_of("train_block[old]")
    tree = store.put_tree(make_folder(tmp_path / "old", {"model.bin": b"old"}))
    store._io.write_atomic(f"checkpoints/{key}/step_{5:012d}.json",
                           json.dumps({"tree": tree, "step": 5}).encode())
    ck = store.checkpointer(key, claim=True)
    assert ck.steps() == [5] and read_folder(ck.latest()) == {"model.bin": b"old"}
    ck.save(6, make_folder(tmp_path / "n6", {"model.bin": b"6"}))
    ck.save(7, make_folder(tmp_path / "n7", {"model.bin": b"7"}))
    assert ck.steps() == [6, 7] and store._io.size(f"checkpoints/{key}/step_{5:012d}.json") is None


def test_checkpointer_refuses_bad_arguments(store, tmp_path):
    with pytest.raises(ValueError):
        store.checkpointer("not-a-key")
    with pytest.raises(ValueError):
        store.checkpointer(key_of("x")).save(-1, tmp_path)


# ---------------------------------------------------------------------------------------- runs

def test_run_records(store):
    store.begin_run("2024-01-01T00-00_demo", {"config": "demo.yaml"})
    with pytest.raises(StoreError, match="exists"):
        store.begin_run("2024-01-01T00-00_demo")
    tree = store.put_bytes(Tree({}).manifest())
    store.update_run("2024-01-01T00-00_demo", {"ingest": {"state": "running"}})
    rec = store.update_run("2024-01-01T00-00_demo", {"ingest": {"state": "done", "outputs": tree,
                                                                "cached": True}})
    assert rec["nodes"]["ingest"] == {"state": "done", "outputs": tree, "cached": True}
    with pytest.raises(ValueError):
        store.update_run("2024-01-01T00-00_demo", {"x": {"key": "bogus"}})
    rec = store.finish_run("2024-01-01T00-00_demo", "succeeded")
    assert rec["state"] == "succeeded" and rec["finished"] >= rec["created"]
    with pytest.raises(ValueError):
        store.finish_run("2024-01-01T00-00_demo", "running")
    with pytest.raises(ValueError):
        store.begin_run("../escape")
    with pytest.raises(StoreError):
        store.name_run("best", "no-such-run")


# ----------------------------------------------------------------------------- backends, placement

def test_memory_backend_round_trip(tmp_path):
    store = Store(f"memory://cityweb-test-{uuid.uuid4().hex}/store", cache_dir=tmp_path / "cache")
    assert not store._io.local
    d = store.put_bytes(b"hello memory")
    assert store.get_bytes(d) == b"hello memory" and store.put_bytes(b"hello memory") == d
    files = {"a/b.bin": os.urandom(3000), "c.txt": b"c", "e": b""}
    tree = store.put_tree(make_folder(tmp_path / "src", files, empty_dirs=["z"]))
    assert tree == Store(tmp_path / "local").put_tree(tmp_path / "src")  # same digests everywhere
    assert read_folder(store.materialize(tree)) == files
    key = key_of("memory")
    store.put_action(key, tree, metrics={"n": 1})
    assert store.get_action(key)["metrics"] == {"n": 1}
    store.begin_run("m1")
    store.update_run("m1", {"n": {"key": key, "outputs": tree}})
    ck = store.checkpointer(key)
    ck.save(1, tmp_path / "src")
    assert read_folder(ck.latest()) == files

    fs, rel = store._io.fs, store._obj(store.open_tree(tree).files["c.txt"].digest)
    fs.pipe_file(store._io.abs(rel), b"X")  # corrupt (same size)
    with pytest.raises(CorruptObject):
        store.materialize(tree, tmp_path / "dest")
    assert store.get_action(key) is None
    report = store.verify()
    assert report.bad == [] and report.broken_actions == [key]  # already quarantined on read
    store.finish_run("m1", "succeeded")
    assert store.gc(Roots(keep_last=0, named=False, in_progress=False), grace_s=0).deleted_objects > 0
    assert objects(store) == {}
    assert store.is_node_local()
    with pytest.raises(StoreNotShared):
        store.check_shared(2)


def test_check_shared(tmp_path, monkeypatch):
    local = Store(tmp_path / "s")
    assert Store(f"file://{tmp_path / 's'}").url == local.url  # file:// is the local backend
    local.check_shared(1)
    if local.is_node_local():
        with pytest.raises(StoreNotShared, match="shared=True"):
            local.check_shared(2)
    Store(tmp_path / "s", shared=True).check_shared(8)
    import orchestrator.store.core as store_core
    monkeypatch.setattr(store_core, "_mount_fstype", lambda path: "nfs4")
    assert not local.is_node_local()
    local.check_shared(8)


def test_unreadable_action_record_is_a_miss(store, tmp_path):
    key = key_of("garbled")
    store.put_action(key, store.put_tree(make_folder(tmp_path / "o", {"f": b"x"})))
    Path(store._io.abs(store._act(key))).write_text("{garbled")
    assert store.get_action(key) is None
    assert any(p.name.startswith(key) for p in (Path(store._io.root) / "quarantine").iterdir())


# ------------------------------------------------------- what gc must never lose (issue D1) and
# corruption outside objects/ (D2)

def _named_run(store, tmp_path, name: str, n: int, content: bytes, state="succeeded", plan=False):
    """A run record as ``run`` (or ``plan``) writes it: id ``<name>-<date>-<time>-<pid>``."""
    run_id = f"{'plan-' if plan else ''}{name}-20261216-{n:06d}-1"
    folder = make_folder(tmp_path / f"out-{run_id}", {"common.txt": b"shared", "own.bin": content})
    tree = store.put_tree(folder)
    key = stage_key("train_block", 1, {"run": run_id}, {})
    store.put_action(key, tree)
    meta = {"config": f"{name}.yaml", "name": name, **({"plan": True} if plan else {})}
    store.begin_run(run_id, meta)
    store.update_run(run_id, {"node": {"state": "done", "key": key, "outputs": tree}})
    store.finish_run(run_id, state)
    return key, tree


def _intact(store, key, tree, tmp_path) -> bool:
    if store.get_action(key) is None:
        return False
    store.materialize(tree, tmp_path / f"chk-{uuid.uuid4().hex}")
    return True


def test_plan_records_never_displace_the_newest_succeeded_run(store, tmp_path):
    good = _named_run(store, tmp_path, "toy", 1, b"the finished scene")
    for i in range(5):  # each plan records a run (of the graph's prefix only)
        _named_run(store, tmp_path, "toy", 10 + i, b"prefix %d" % i, plan=True)
    age_everything(Path(store._io.root), 2 * 3600)
    report = store.gc(Roots(keep_last=5), grace_s=600)
    assert good[0] in {store.get_run(r)["nodes"]["node"]["key"] for r in report.root_runs}
    assert _intact(store, *good, tmp_path)
    # and failed runs after it do not displace it either, even with keep_last=1
    for i in range(3):
        _named_run(store, tmp_path, "toy", 20 + i, b"failed %d" % i, state="failed")
    age_everything(Path(store._io.root), 2 * 3600)
    store.gc(Roots(keep_last=1), grace_s=0)
    assert _intact(store, *good, tmp_path)


def test_store_with_a_finished_run_survives_any_sequence_of_plans_failures_and_gc(tmp_path_factory):
    from hypothesis import given, settings, strategies as st

    steps = st.lists(st.tuples(st.sampled_from(["plan", "failed", "other", "gc", "age"]),
                               st.integers(0, 6)), max_size=12)

    @settings(max_examples=25, deadline=None)
    @given(steps)
    def check(seq):
        tmp = tmp_path_factory.mktemp("seq")
        store = Store(tmp / "store")
        good = _named_run(store, tmp, "toy", 1, b"finished")
        for n, (op, k) in enumerate(seq, start=2):
            if op == "plan":
                _named_run(store, tmp, "toy", n, b"plan %d" % n, plan=True)
            elif op in ("failed", "other"):
                name, state = ("toy", "failed") if op == "failed" else ("town", "succeeded")
                _named_run(store, tmp, name, n, b"%s %d" % (op.encode(), n), state=state)
            elif op == "age":
                age_everything(Path(store._io.root), 10 * 24 * 3600)
            else:
                store.gc(Roots(keep_last=k, named=bool(k % 2)), grace_s=float(k))
        assert _intact(store, *good, tmp)

    check()


def test_a_byte_flipped_in_a_cache_folder_is_found_and_rebuilt(tmp_path):
    store = Store(tmp_path / "store")
    tree = store.put_tree(make_folder(tmp_path / "scene", {"manifest.json": b'{"levels": 2}',
                                                           "a/b.bin": b"x" * 100}))
    folder = store.materialize(tree)
    target = folder / "manifest.json"
    os.chmod(folder, 0o755)
    os.chmod(target, 0o644)
    target.write_bytes(b'{"levels": 3}')  # same size, other content
    assert not store.verify().ok  # verify covers cache/ ...
    again = Store(tmp_path / "store").materialize(tree)  # ... and rebuilds it on next use
    assert (again / "manifest.json").read_bytes() == b'{"levels": 2}'
    assert store.verify().ok


@pytest.mark.parametrize("change", ["edit", "extra", "remove"])
def test_materialize_checks_a_cache_folder_on_first_use_in_a_process(tmp_path, change):
    store = Store(tmp_path / "store")
    tree = store.put_tree(make_folder(tmp_path / "scene", {"manifest.json": b'{"ok": true}'}))
    folder = store.materialize(tree)
    os.chmod(folder, 0o755)
    os.chmod(folder / "manifest.json", 0o644)
    if change == "edit":
        (folder / "manifest.json").write_bytes(b'{"ok": fals}')
    elif change == "extra":
        (folder / "evil.js").write_bytes(b"alert(1)")
    else:
        (folder / "manifest.json").unlink()
    fresh = subprocess.run(
        [sys.executable, "-c", "import sys; from orchestrator.store import Store; "
         "p = Store(sys.argv[1]).materialize(sys.argv[2]); "
         "print(sorted(x.name for x in p.iterdir()), (p / 'manifest.json').read_text())",
         str(tmp_path / "store"), tree], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert fresh.returncode == 0, fresh.stderr
    assert fresh.stdout.strip() == "['manifest.json'] {\"ok\": true}"


def test_a_byte_flipped_in_an_action_record_is_a_miss_and_verify_reports_it(store, tmp_path):
    key, tree = _named_run(store, tmp_path, "toy", 1, b"out")
    rel = Path(store._io.abs(store._act(key)))
    text = rel.read_text()
    os.chmod(rel, 0o644)
    rel.write_text(text.replace('"wall_s": null', '"wall_s": 7'))  # still valid JSON
    assert '"wall_s": 7' in rel.read_text()
    assert not store.verify().ok
    assert store.get_action(key) is None
