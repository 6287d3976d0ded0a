"""``python -m orchestrator {run,plan,status,report,gc,verify,synth}``.

``run`` starts an embedded single-node Ray unless it finds a cluster to join: under
``ray job submit`` the ``RAY_ADDRESS`` variable points at it, and ``--address`` overrides both.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import math
import os
import sys
import time
from pathlib import Path

from workers.common import BadInput


def open_store(cfg, base: Path):
    """The store a loaded config names (``store.url`` relative to the config's folder ``base``)."""
    from orchestrator import config
    from orchestrator.store import Store

    return Store(config.store_location(cfg, base), shared=cfg.store.shared)


def _store_is_new(cfg, base: Path) -> bool:
    """A local store that does not exist yet (a run that fails on bad input removes it again)."""
    from orchestrator import config

    return "://" not in cfg.store.url and not Path(config.store_location(cfg, base)).exists()


def _export_scene(store, digest: str, dest: Path) -> Path:
    """Copy the packaged scene out of the store to a stable folder (replaced on each run)."""
    import shutil

    if dest.exists():
        shutil.rmtree(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(store.materialize(digest), dest)
    for path in [dest, *dest.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)
    return dest


def _scenes_dir(store, base: Path) -> Path | None:
    """Where ``run`` exports scenes: beside a local store (configs/.store -> configs/scenes/), else
    beside the config, unless that is Ray's temporary copy of a job's working dir (then none)."""
    from orchestrator import config

    if store.protocol == "local":
        return Path(store.url).parent / "scenes"
    return None if config.ray_job_copy(base) else base / "scenes"


def _plain_ray_logs() -> None:
    """Without a terminal, the task lines Ray forwards to the driver come without colour codes
    (its prefix and the "[repeated 4x]" note of its deduplication have them): a log file or CI gets
    plain lines, every one. Ray reads both variables when it is first imported."""
    if not sys.stderr.isatty():
        os.environ.setdefault("RAY_COLOR_PREFIX", "0")
        os.environ.setdefault("RAY_DEDUP_LOGS", "0")


def connect(cfg, address: str | None) -> str:
    """Start or join Ray (``address``, else $RAY_ADDRESS, else the config's ``ray.address``);
    returns the mode ('local' or the address joined)."""
    _plain_ray_logs()
    import ray

    address = address or os.environ.get("RAY_ADDRESS") or cfg.ray.address
    if address == "local":
        # Keeps the embedded single-node cluster on 127.0.0.1 (a head with it set refuses other
        # nodes, so it is set for local mode only).
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        # address="local" (not num_cpus alone): a stale ray_current_cluster file would
        # otherwise make ray.init try to join a dead cluster.
        ray.init(address="local", num_cpus=cfg.ray.num_cpus, num_gpus=cfg.ray.num_gpus,
                 include_dashboard=cfg.ray.dashboard, dashboard_host="127.0.0.1",
                 logging_level="warning", log_to_driver=True)
        return "local"
    ray.init(address=address, logging_level="warning")
    return address


def _driver(cfg, base, store, run_id, use_ray, progress=None, prior=None, stages=None, frame=None):
    from orchestrator import plan as planmod
    from orchestrator.dag import Driver

    plan = planmod.build(cfg, base, frame)
    plan.warm = planmod.resolve_warm(cfg, store)

    def expand(node, folder):
        new = planmod.expand(cfg, plan, node, folder)
        if stages is not None:  # a cut graph: the plan keeps only the nodes that run
            new = [n for n in new if n.stage in stages]
            plan.nodes[:] = [n for n in plan.nodes if n.stage in stages]
        return new

    return plan, Driver(plan, store, expand, run_id, use_ray=use_ray, on_change=progress, prior=prior)


def run_graph(cfg, base: Path, store, run_id: str, *, address: str | None = None,
              use_ray: bool = True, stages: tuple[str, ...] | None = None, progress: bool = True,
              announce=None, frame=None):
    """Drive the graph of ``cfg`` under the begun run record ``run_id``, as ``run`` does; returns
    (the nodes' runs, the driver of the last pass, how it ran: 'cache', 'in-process' or the mode
    of ``connect``).

    A rerun whose every node is in the store needs no Ray at all: a first pass in this process
    resolves the cache. It also checks a user's dataset (before any of it is stored), so bad
    input fails there. Then Ray runs what is left, with the live progress view
    (``orchestrator.monitor.Progress``) unless ``progress`` is false; ``announce(line)`` gets the
    cost model's prediction for what is left before it starts (:func:`predicted_line`).
    ``use_ray=False`` computes the misses in the first pass instead; ``stages``: only the nodes
    of these stages run (a benchmark's cut graph); ``frame``: the pinned inputs of
    ``ingest.frame_from`` (``plan.resolve_frame``), resolved here once for both passes when not given.
    """
    from orchestrator import monitor, plan as planmod

    if frame is None:
        frame = planmod.resolve_frame(cfg, store)
    _, first = _driver(cfg, base, store, run_id, use_ray=False, stages=stages, frame=frame)
    first.cached_only = use_ray
    runs, driver, mode = first.run(), first, "cache" if use_ray else "in-process"
    if use_ray and not first.complete:
        import ray

        mode = connect(cfg, address)
        view = monitor.Progress() if progress else None
        try:
            store.check_shared(len([n for n in ray.nodes() if n.get("Alive")]))
            if announce is not None:
                announce(predicted_line(cfg, base, store, first.runs, ray.cluster_resources()))
            _, driver = _driver(cfg, base, store, run_id, use_ray=True, progress=view,
                                prior=first, stages=stages, frame=frame)
            runs = driver.run()
        finally:
            if view is not None:
                view.close()
            ray.shutdown()
    return runs, driver, mode


def predicted_line(cfg, base, store, runs: dict, cluster: dict) -> str:
    """What ``run`` says before Ray starts the graph: the cost model's makespan (``plan``'s model,
    orchestrator/costmodel.py) for the nodes not found in the store, on the cluster's GPUs, or on a
    CPU cluster its worker slots (CPUs / ``resources.train_block.num_cpus``); from the computed
    partition when the store has it, else from ``partition.grid``."""
    from orchestrator import costmodel

    cached = {name for name, r in runs.items() if r.state.value == "cached"}
    try:
        pred = _prediction(cfg, base, store, {name: r.digest for name, r in runs.items()})
        source = "the partition"
        if pred is None:
            pred, source = costmodel.predict(cfg, base=base), "partition.grid"
    except Exception as e:  # noqa: BLE001 - a prediction never stops a run
        return f"predicted: unknown ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
    if pred.device == "gpu":
        slots, unit = int(cluster.get("GPU", 0)), "GPUs"
    else:
        slots, unit = int(cluster.get("CPU", 1) // max(cfg.resources.train_block.num_cpus, 1)), "worker slots"
    seconds, _ = costmodel.remaining(pred, cached, slots)
    if math.isinf(seconds):  # an autoscaler may still add them: said, not refused
        gang = max((t for t in pred.tasks if t.gang and t.name not in cached), key=lambda t: t.gpus)
        return (f"predicted: waits for {gang.gpus:g} {unit} at once ({gang.name} runs on a group of workers), "
                f"the cluster has {max(slots, 1)}")
    return (f"predicted: {_duration(seconds)} on {max(slots, 1)} {unit} (cost model, blocks from {source}; "
            f"{len(cached)} nodes found in the store)")


def _duration(seconds: float) -> str:
    """``_duration(949.2)`` -> ``"949 s (15.8 min)"``."""
    return f"{seconds:.0f} s" + (f" ({seconds / 60:.1f} min)" if seconds >= 120 else "")


def _rollback(store, run_id, driver, created: bool) -> None:
    """Bad input: the run leaves the store as it found it (orchestrator.dag.discard_run); a
    local store that this run created is removed again if nothing else appeared in it."""
    from orchestrator.dag import discard_run

    discard_run(store, run_id, driver.runs, driver.external)
    if created:
        _remove_new_store(store)


def _remove_new_store(store) -> None:
    """Remove a local store that this command created, if nothing but its empty folders (and
    materialized copies) appeared in it."""
    import shutil

    root = Path(store.url)
    if store.protocol == "local" and not any(
            p.is_file() for p in root.rglob("*") if "cache" not in p.relative_to(root).parts[:1]):
        for dirpath, _, _ in os.walk(root):
            os.chmod(dirpath, 0o755)
        shutil.rmtree(root, ignore_errors=True)


def _resolve_frame(cfg, store, created: bool) -> dict:
    """``plan.resolve_frame`` before anything is written: a bad pin leaves a store that this
    command created as it found it (absent)."""
    from orchestrator import plan as planmod

    try:
        return planmod.resolve_frame(cfg, store)
    except BadInput:
        if created:
            _remove_new_store(store)
        raise


def cmd_run(args) -> int:
    from orchestrator import config, monitor

    _plain_ray_logs()
    cfg, base = config.load(args.config, store=args.store, sets=args.set)
    created = _store_is_new(cfg, base)
    store = open_store(cfg, base)
    for old in store.close_interrupted_runs():
        print(f"closed run {old}: its driver is gone (interrupted); a rerun resumes its checkpoints")
    frame = _resolve_frame(cfg, store, created)
    run_id = f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    store.begin_run(run_id, {"config": str(Path(args.config).resolve()), "name": cfg.name,
                             **({"overrides": list(args.set)} if args.set else {})})
    t0 = time.time()
    said: list[str] = []

    def announce(line: str) -> None:
        said.append(line)
        print(line, flush=True)

    runs, driver, mode = run_graph(cfg, base, store, run_id, address=args.address, announce=announce, frame=frame)
    bad = [r for r in runs.values() if r.bad_input]
    if bad:
        _rollback(store, run_id, driver, created)
        print(monitor.summary(runs, time.time() - t0))
        print(f"run {run_id} ({mode}): bad input; rolled back, nothing stored in {store.url}")
        for r in bad:
            print(f"error: {r.node.name}: {r.error.splitlines()[0]}", file=sys.stderr)
        return 2
    ok = all(r.state.value in ("done", "cached") for r in runs.values())
    store.finish_run(run_id, "succeeded" if ok else "failed")
    predicted = node_predictions(cfg, base, store, {n: r.digest for n, r in runs.items()})
    print(monitor.summary(runs, time.time() - t0, predicted))
    print(f"run {run_id} ({mode}): {'succeeded' if ok else 'failed'} in {_duration(time.time() - t0)}"
          + (f"; {said[0]}" if said else "") + f"; store {store.url}")
    scenes = _scenes_dir(store, base)
    if ok and "package" in runs and scenes is None:
        print(f"scene: package output {runs['package'].digest} in the store (no local folder to export "
              "to: the config lies in Ray's temporary copy of the working dir)")
    elif ok and "package" in runs:
        scene = _export_scene(store, runs["package"].digest, scenes / cfg.name)
        if "viewer_check" in runs:  # the check's screenshots and compared views, beside the scene
            _export_scene(store, runs["viewer_check"].digest, scene / "check")
        print(f"scene: {scene}\nview it: python -m orchestrator serve {scene}")
    for r in runs.values():
        if r.state.value == "failed":
            print(f"error: {r.node.name}: {r.error.splitlines()[0]}", file=sys.stderr)
    return 0 if ok else 1


def cmd_plan(args) -> int:
    """Runs the cheap prefix (source, sfm for photos without poses, ingest, partition, and every
    level-0 block's gather) in-process to know the blocks, then prints the graph, which blocks are
    cached and why the others train, what sfm registered, and the predicted cost
    (orchestrator/costmodel.py). Without the dataset (planning a cluster run from a laptop) the
    blocks come from ``partition.grid`` and nothing is stored."""
    from orchestrator import config, costmodel, plan as planmod
    from workers import ingest, partition

    cfg, base = config.load(args.config, store=args.store, sets=args.set)
    if cfg.source.kind != "synth" and not (base / cfg.source.path).exists():
        blocks, _ = costmodel.blocks_from_grid(cfg, costmodel.capture_for(cfg))
        plan = costmodel.graph_nodes(cfg, blocks, base)
        plan.left_out.append({"what": "blocks from the data", "reason": (
            f"dataset {(base / cfg.source.path).resolve()} not found: blocks predicted from "
            f"partition.grid {'x'.join(map(str, cfg.partition.grid or (1, 1)))} (merges, drops "
            "and levels need the cameras)")})
        print(planmod.describe(plan))
        print()
        print(costmodel.report(costmodel.predict(cfg, plan=plan, base=base)))
        return 0
    created = _store_is_new(cfg, base)
    store = open_store(cfg, base)
    frame = _resolve_frame(cfg, store, created)
    # The record pins the prefix against a concurrent gc while it is computed. A plan is not a
    # run: the record goes when the plan ends (the prefix's actions stay cached), and a plan that
    # fails on bad input leaves the store as it found it, like run.
    run_id = f"plan-{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    store.begin_run(run_id, {"config": str(Path(args.config).resolve()), "plan": True,
                             "name": cfg.name})
    # the prefix and every block's data (gather: cheap, no training), so that each train_block's key
    # is known and the plan can say which blocks are cached and why the others train
    _, driver = _driver(cfg, base, store, run_id, use_ray=False, frame=frame,
                        stages=(planmod.SYNTH, planmod.SFM, planmod.INGEST, planmod.PARTITION, planmod.GATHER))
    try:
        runs = driver.run()
    except BaseException:
        store.delete_run(run_id)
        raise
    failed = [r for r in runs.values() if r.state.value == "failed"]
    bad = [r for r in failed if r.bad_input]
    if bad:
        _rollback(store, run_id, driver, created)
        raise BadInput(f"{bad[0].node.name}: {bad[0].error.splitlines()[0]}")
    store.delete_run(run_id)
    if failed:
        print(f"error: {failed[0].node.name}: {failed[0].error.splitlines()[0]}", file=sys.stderr)
        return 1
    folder = store.materialize(runs["partition"].digest)
    plan = planmod.build(cfg, base, frame)
    plan.warm = planmod.resolve_warm(cfg, store)
    planmod.expand(cfg, plan, plan.node("partition"), lambda: folder)
    part = partition.Partition.load(folder)
    print(planmod.describe(plan, part.summary()))
    print()
    print(_training_lines(cfg, store, plan, runs, pinned=bool(frame)))
    if planmod.SFM in runs:  # photos posed by structure from motion: what it registered and left out
        from workers import sfm

        print()
        print(sfm.summary(store.materialize(runs[planmod.SFM].digest)))
    scene = ingest.Scene.load(store.materialize(runs["ingest"].digest))
    print()
    print(costmodel.report(costmodel.predict_run(cfg, part, scene, plan=plan)))
    return 0


def _training_lines(cfg, store, plan, runs: dict, pinned: bool) -> str:
    """Per level-0 block: whether its train_block is in the store (its key follows the block's
    gathered data, docs/design.md §2.7) and, if not, what changed since the newest run of this config
    that gathered it (``plan.data_changes``)."""
    from orchestrator import plan as planmod
    from orchestrator.dag import node_key
    from workers.blockdata import DATA_JSON
    from workers.common import read_json

    earlier = planmod.succeeded_runs(store, cfg.name)
    lines, cached = [], 0
    trains = [n for n in plan.nodes if n.stage == planmod.TRAIN_BLOCK]
    for n in trains:
        g = runs.get(planmod.node_name(planmod.GATHER, n.block))
        if g is None or not g.digest:
            lines.append(f"  {n.name:<28} unknown: its data was not gathered")
            continue
        if store.get_action(node_key(n, {"data": g.digest})) is not None:
            cached += 1
            lines.append(f"  {n.name:<28} cached")
            continue
        now = read_json(store.materialize(g.digest) / DATA_JSON, DATA_JSON)
        before = None
        for r in reversed(earlier):
            out = (r.get("nodes", {}).get(g.node.name) or {}).get("outputs")
            if out:
                before = read_json(store.materialize(out) / DATA_JSON, DATA_JSON)
                break
        how = (f" (warm: from {n.warm.node}@{n.warm.run_id}, {n.recipe.warm_steps} steps)" if n.warm is not None
               else "")
        lines.append(f"  {n.name:<28} trains{how}: {planmod.data_changes(now, before, pinned)}")
    head = f"training: {cached} of {len(trains)} blocks cached, {len(trains) - cached} to train"
    return "\n".join([head, *lines])


def cmd_status(args) -> int:
    from orchestrator import config

    _at_least("--last", args.last, 1)
    if args.watch is not None and args.watch <= 0:
        raise BadInput(f"--watch: expected seconds > 0, got {args.watch:g}")
    cfg, base = config.load(args.config, store=args.store)
    store = open_store(cfg, base)
    if args.watch is not None:
        return _watch(cfg, store, args.watch)
    runs = store.list_runs()
    if not runs:
        print("no runs")
        return 0
    for rec in runs[-args.last:]:
        nodes = rec.get("nodes", {})
        states = {}
        for n in nodes.values():
            states[n["state"]] = states.get(n["state"], 0) + 1
        state = rec.get("state", "?")
        if store.driver_gone(rec):
            state = "running, but its driver is gone (interrupted)"
        elif rec.get("interrupted"):
            state += " (interrupted)"
        print(f"{rec['run_id']}: {state}  " + ", ".join(f"{v} {k}" for k, v in sorted(states.items())))
    from orchestrator import monitor

    newest = _newest_run(cfg, runs)
    if newest and newest.get("state") == "running" and not store.driver_gone(newest):
        print(monitor.live_view(newest, store.live(newest["run_id"])))
    nodes = newest.get("nodes", {}) if newest else {}
    if nodes:  # this config's newest run node by node: measured time and peak memory beside the prediction
        predicted = node_predictions(cfg, base, store, {name: n.get("outputs") for name, n in nodes.items()})
        print(monitor.node_table([(name, n["state"], n.get("wall_s") or 0.0, n.get("attempts", 0),
                                   n.get("metrics") or {}, n.get("usage") or {}) for name, n in nodes.items()],
                                 predicted))
    return 0


def _newest_run(cfg, runs: list[dict]) -> dict | None:
    """This config's newest run record of ``runs`` (``Store.list_runs``, plans left out), or None."""
    from orchestrator.store import is_plan_record, run_config_name

    own = [r for r in runs if run_config_name(r) == cfg.name and not is_plan_record(r)]
    return own[-1] if own else None


def _watch(cfg, store, every_s: float) -> int:
    """``status --watch``: this config's newest run, redrawn every ``every_s`` seconds while it runs
    (in place on a terminal, appended blocks elsewhere), until it ends or Ctrl-C."""
    from orchestrator import monitor

    tty = sys.stdout.isatty()
    try:
        while True:
            rec = _newest_run(cfg, store.list_runs())
            if rec is None:
                print("no runs")
                return 0
            running = rec.get("state") == "running" and not store.driver_gone(rec)
            try:
                live = store.live(rec["run_id"]) if running else {}
            except OSError:
                live = {}
            text = monitor.live_view(rec, live)
            if not running and rec.get("state") == "running":
                text += "\n(its driver is gone: interrupted)"
            print(("\x1b[H\x1b[2J" if tty else "") + text + ("" if tty else "\n"), flush=True)
            if not running:
                return 0
            time.sleep(every_s)
    except KeyboardInterrupt:
        return 0


def node_predictions(cfg, base, store, digests: dict[str, str | None]) -> dict[str, tuple[float, float]]:
    """node -> (seconds, host GB) the cost model predicts for a run whose ingest and partition
    artifacts are ``digests['ingest']``, ``digests['partition']`` (as ``plan`` prints them); empty
    before both exist."""
    pred = _prediction(cfg, base, store, digests)
    return {} if pred is None else {t.name: (t.seconds, t.host_gb) for t in pred.tasks}


def _prediction(cfg, base, store, digests: dict[str, str | None]):
    """The cost model's prediction from a run's computed ingest and partition artifacts
    (``costmodel.predict_run``), or None before both exist."""
    from orchestrator import costmodel, plan as planmod
    from workers import ingest, partition

    if not (digests.get(planmod.INGEST) and digests.get(planmod.PARTITION)):
        return None
    part = partition.Partition.load(store.materialize(digests[planmod.PARTITION]))
    scene = ingest.Scene.load(store.materialize(digests[planmod.INGEST]))
    return costmodel.predict_run(cfg, part, scene, base=base)


def cmd_report(args) -> int:
    from orchestrator import config

    cfg, base = config.load(args.config, store=args.store)
    store = open_store(cfg, base)
    from orchestrator.store import is_plan_record

    runs = [r for r in store.list_runs() if not is_plan_record(r)]
    rec = next((r for r in runs if r["run_id"] == args.run), None) if args.run else (
        runs[-1] if runs else None)
    if rec is None:
        raise BadInput(f"run {args.run or '(latest)'}: not found in {store.url}")
    from orchestrator.report import write_report

    page = write_report(store, rec, Path(args.out or f"report-{rec['run_id']}"))
    print(f"wrote {page} (plots and report.json beside it)")
    return 0


def cmd_gc(args) -> int:
    from orchestrator import config

    cfg, base = config.load(args.config, store=args.store)
    store = open_store(cfg, base)
    from orchestrator.store import Roots

    report = store.gc(Roots(keep_last=cfg.store.keep_runs), grace_s=args.grace_s)
    print(json.dumps(dataclasses.asdict(report), sort_keys=True))
    return 0


def cmd_verify(args) -> int:
    from orchestrator import config

    if args.sample is not None:
        _at_least("--sample", args.sample, 1)
    cfg, base = config.load(args.config, store=args.store)
    store = open_store(cfg, base)
    report = store.verify(sample=args.sample)
    print(f"verified {report.checked} objects ({report.bytes} bytes) in {store.url}: "
          f"{len(report.bad)} corrupt, quarantined; {len(report.broken_actions or [])} broken actions")
    for d in report.bad + (report.broken_actions or []):
        print(f"  {d}")
    return 0 if report.ok else 1


def _at_least(flag: str, value: int, low: int) -> None:
    """A count flag checked before the config or the store is touched."""
    if value < low:
        raise BadInput(f"{flag}: expected an integer >= {low}, got {value}")


#: errnos that mean the path given is wrong (bad input, exit 2) rather than the machine (exit 1)
_PATH_ERRNOS = frozenset({errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EISDIR})


def _os_error(args, e: OSError) -> tuple[str, int]:
    """A full disk, a read-only or unreachable store as one line naming the file (or, when the
    error has none, the config's store) and the exit code."""
    where = e.filename
    if where is None and getattr(args, "config", None):
        where = _store_named_by(args.config, getattr(args, "store", None))
    return (f"{where}: " if where else "") + (e.strerror or str(e)), 2 if e.errno in _PATH_ERRNOS else 1


def _store_named_by(path: str, store: str | None = None) -> str | None:
    """The store a config names (for an error that names no file), or None if it cannot be read."""
    from orchestrator import config

    try:
        cfg, base = config.load(path, store=store)
    except BadInput:
        return None
    return f"store {config.store_location(cfg, base)}"


STORE_HELP = ("store URL or path instead of the config's store.url (a relative path is taken from "
              "the current directory); not part of any cache key")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from orchestrator import serve

    if argv[:1] == ["synth"]:
        from workers import synth
        return synth.main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m orchestrator", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("synth", help="generate the procedural city (see --help of that command)")
    r = sub.add_parser("run", help="run the graph on Ray (embedded single node or a cluster)")
    r.add_argument("config")
    r.add_argument("--store", help=STORE_HELP)
    r.add_argument("--address", help="Ray address: local, auto or ray://... (default: "
                                     "$RAY_ADDRESS, else the config's ray.address)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (dotted: --set train.steps=200; values are YAML; "
                        "repeatable); recorded in the run record, and keys the nodes it changes")
    r.set_defaults(fn=cmd_run)
    pl = sub.add_parser("plan", help="print the graph the run would execute")
    pl.add_argument("config")
    pl.add_argument("--store", help=STORE_HELP)
    pl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, as run takes it (plan what that run would do)")
    pl.set_defaults(fn=cmd_plan)
    st = sub.add_parser("status", help="recent runs and their node states")
    st.add_argument("config")
    st.add_argument("--store", help=STORE_HELP)
    st.add_argument("--last", type=int, default=5)
    st.add_argument("--watch", nargs="?", type=float, const=2.0, default=None, metavar="SECONDS",
                    help="follow this config's newest run live (step, rays/s, PSNR, ETA per running node), "
                         "every SECONDS (default 2), until it ends")
    st.set_defaults(fn=cmd_status)
    rp = sub.add_parser("report", help="error against run time for a run")
    rp.add_argument("config")
    rp.add_argument("--store", help=STORE_HELP)
    rp.add_argument("--run", help="run id (default: the latest)")
    rp.add_argument("--out", help="output folder (index.html, PNG plots, report.json)")
    rp.set_defaults(fn=cmd_report)
    g = sub.add_parser("gc", help="delete artifacts unreachable from the kept runs")
    g.add_argument("config")
    g.add_argument("--store", help=STORE_HELP)
    g.add_argument("--grace-s", type=float, default=3600.0)
    g.set_defaults(fn=cmd_gc)
    v = sub.add_parser("verify", help="rehash the store's objects")
    v.add_argument("config")
    v.add_argument("--store", help=STORE_HELP)
    v.add_argument("--sample", type=int, default=None, help="check only N random objects")
    v.set_defaults(fn=cmd_verify)
    serve.add_parser(sub)
    args = p.parse_args(argv)
    from orchestrator.store import StoreError

    try:
        return args.fn(args)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        line, rc = _os_error(args, e)
        print(f"error: {line}", file=sys.stderr)
        return rc
    except StoreError as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 1
