"""Runs the plan as a graph of Ray tasks whose artifacts live in the store.

The driver owns the graph: it computes each node's cache key from its recipe and its inputs'
digests, skips nodes whose action record exists (a cache hit), submits every ready node as a named
Ray task with its resources, and drives completion with ``ray.wait``. Only digests travel through
Ray; bulk data moves through the store. The node states and the failure policy are explicit and
pure, so they are tested without a cluster.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import importlib
import os
import sys
import shutil
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from orchestrator import monitor
from orchestrator.hashing import hash_struct, stage_key
from orchestrator.plan import Node, Plan, source_of, warm_node
from orchestrator.store import Fenced, Store, StoreError, hash_tree
from orchestrator.usage import PeakMemory
from workers.common import PEAK_KEY, BadInput, GroupResources, key_dict, parse, to_dict, workers_of


class State(str, enum.Enum):
    PENDING = "pending"      # waiting for inputs
    RUNNING = "running"      # submitted to Ray
    CACHED = "cached"        # action record found: not run
    DONE = "done"            # computed in this run
    FAILED = "failed"        # gave up (see error)
    CANCELLED = "cancelled"  # an upstream node failed


TERMINAL = {State.CACHED, State.DONE, State.FAILED, State.CANCELLED}
# how often the driver reads running nodes' live metrics into the run record and redraws the
# progress; CITYWEB_PROGRESS_S sets it and the workers' progress lines (workers.submodel.Heartbeat)
LIVE_POLL_S = float(os.environ.get("CITYWEB_PROGRESS_S", 5.0))
AWAIT_POLL_S = 0.5  # how often a node fenced by a concurrent attempt looks for that one's result
AWAIT_S = 3600.0    # how long it waits before it claims the node again itself


# Stages whose task gets a Ray worker process of its own (``max_calls=1``): the procedural city's
# renderer keeps its peak allocation in the process (the allocator does not hand it back), which
# the tasks Ray runs next in that worker would carry (docs/benchmarks.md, "Stage cost against the
# cost model at two image sizes"); sfm leaves pycolmap (its glog handler, the mapper's heap) behind.
OWN_PROCESS = frozenset({"synth", "sfm"})


class TransientError(Exception):
    """An error worth retrying (I/O hiccup, lost object): the task reruns from its checkpoint."""


@dataclass
class NodeRun:
    node: Node
    state: State = State.PENDING
    key: str | None = None
    digest: str | None = None
    attempts: int = 0
    wall_s: float = 0.0
    metrics: dict = field(default_factory=dict)
    error: str | None = None
    bad_input: bool = False      # failed on the user's input (the run then stores nothing)
    node_id: str | None = None   # the Ray node that computed it
    started: float | None = None  # epoch seconds of the task body's start and end (computed nodes)
    ended: float | None = None
    live: dict = field(default_factory=dict)  # newest step/loss/PSNR the task published
    usage: dict = field(default_factory=dict)  # peak memory of the computation (orchestrator.usage)


def should_retry(error: BaseException, attempts: int, max_retries: int) -> bool:
    """The failure policy. Bad input never heals by retrying; lost workers, nodes and objects and
    transient I/O errors do, up to the node's retry budget. (Ray itself already retried the task
    ``max_retries`` times for process deaths before the error reached the driver.)"""
    if isinstance(error, BadInput):
        return False
    cause = getattr(error, "cause", None)
    if isinstance(cause, BadInput):
        return False
    retriable = (TransientError, OSError, TimeoutError)
    try:
        import ray.exceptions as rex
        retriable += (rex.WorkerCrashedError, rex.NodeDiedError, rex.ObjectLostError,
                      rex.OwnerDiedError, rex.TaskUnschedulableError)
    except ImportError:
        pass
    hit = isinstance(error, retriable) or isinstance(cause, retriable)
    return hit and attempts <= max_retries


def node_key(node: Node, input_digests: dict[str, str]) -> str:
    stage = importlib.import_module(f"workers.{node.stage}")
    return stage_key(stage.STAGE, stage.VERSION, key_dict(node.recipe), input_digests)


def execute(store_url: str, stage_name: str, recipe: dict, inputs: dict[str, str], key: str,
            name: str, run_id: str | None = None) -> dict:
    """The body of every task: materialize inputs, run the stage, store its output, record it.

    ``inputs`` maps input names to a digest, or ``digest/path`` for a folder inside an artifact.
    While the stage runs, its newest metrics go to the store's live record of ``run_id``; the
    final ones come back as ``live`` (docs/metrics.md).

    Runs inside a Ray worker or in-process (``plan`` and tests); identical either way.
    """
    import torch

    threads = int(float(os.environ.get("CITYWEB_NUM_CPUS", os.environ.get("OMP_NUM_THREADS", 1))))
    torch.set_num_threads(max(1, threads))
    store = Store(store_url)
    stage = importlib.import_module(f"workers.{stage_name}")
    rec = parse(stage.Recipe, recipe, stage_name)
    folders = {}
    for k, ref in inputs.items():
        digest, _, sub = ref.partition("/")
        folders[k] = store.materialize(digest) / sub if sub else store.materialize(digest)
    group = GroupResources.from_env() if workers_of(rec) > 1 else None
    work = Path(tempfile.mkdtemp(prefix=f"cityweb-{stage_name}-",
                                 dir=store.scratch_dir() if group is not None and group.spread else None))
    out = work / "out"
    out.mkdir()
    t0 = time.time()
    try:
        sink = (lambda values: store.put_live(run_id, name, values)) if run_id else None
        with monitor.watch_log(out / "log.jsonl", name, sink=sink, initial={"started": t0}) as live, \
                PeakMemory() as peak:
            ckpt = store.checkpointer(key, claim=True)  # fences any older attempt still running
            metrics = stage.run(rec, folders, out, ckpt=ckpt) or {}
        wall = time.time() - t0
        ckpt.check()  # an attempt that was taken over records nothing
        digest = store.put_tree(out)
        used = peak.as_dict()
        if isinstance(metrics.get(PEAK_KEY), (int, float)):
            # a group stage: this task only waited; what its node needs is a worker's peak
            used["peak_rss_gb"] = max(used.get("peak_rss_gb") or 0.0, float(metrics[PEAK_KEY]))
        store.put_action(key, digest, metrics=metrics, wall_s=wall, ray_task_id=_task_id(), usage=used)
        return {"digest": digest, "metrics": metrics, "wall_s": wall, "node_id": _node_id(),
                "started": t0, "ended": time.time(), "live": dict(live), "usage": used}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _task_id() -> str | None:
    try:
        import ray
        if ray.is_initialized():
            return ray.get_runtime_context().get_task_id()
    except Exception:
        pass
    return None


def _node_id() -> str | None:
    try:
        import ray
        if ray.is_initialized():
            return ray.get_runtime_context().get_node_id()
    except Exception:
        pass
    return None


def tree_digest(folder: Path) -> str:
    """The digest ``Store.put_tree(folder)`` returns, computed without writing anything."""
    try:
        return hash_tree(folder)
    except (StoreError, NotADirectoryError) as e:
        raise BadInput(f"{folder}: {e} (a dataset must be a folder of plain files)") from None


def _preflight_ingest(recipe, inputs: dict[str, Path]) -> None:
    """ingest's own checks of a user's dataset (read, validate every image and pose, split,
    normalize) without copying or writing anything: what ``ingest.run`` does before its output."""
    from workers import ingest

    source = Path(inputs["source"])
    with _native_stderr_held():
        raw = ingest.read_source(source, recipe)
        ingest.validate(raw, recipe, source)
        ingest.split_views(raw.names, recipe, source, raw.model_file)
        ingest.normalize(raw, recipe, inputs.get("frame"))


@contextlib.contextmanager
def _native_stderr_held():
    """Hold what C libraries print on file descriptor 2 (libpng's 'libpng error: ...'): on bad
    input the one-line error already carries it (OpenImageIO's message); otherwise replay it."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real fd 2 (embedded interpreters): nothing to hold
        yield
        return
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        replay = True
        try:
            yield
        except BadInput:
            replay = False
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if replay:
                held.seek(0)
                data = held.read()
                if data:
                    sys.stderr.write(data.decode(errors="replace"))


def _preflight_sfm(recipe, inputs: dict[str, Path]) -> None:
    """sfm's checks of a user's photo folder from the photos' headers (names, sizes, at least 3),
    before any of it is stored; decoding and the reconstruction itself are the task's."""
    from workers import sfm

    with _native_stderr_held():
        sfm.check_source(recipe, Path(inputs["source"]))


# Checks of a node's external (user) inputs, run before they are stored (see Driver._start).
PREFLIGHT: dict[str, Callable[[Any, dict[str, Path]], None]] = {"ingest": _preflight_ingest, "sfm": _preflight_sfm}


class Driver:
    """Drives a plan to completion on Ray (``use_ray=True``) or in this process (for ``plan``)."""

    def __init__(self, plan: Plan, store: Store, expand: Callable[[Node, Callable[[], Path]], list[Node]],
                 run_id: str, use_ray: bool = True, on_change: Callable[["Driver"], None] | None = None,
                 cached_only: bool = False, prior: "Driver | None" = None):
        self.plan = plan
        self.store = store
        self.expand = expand
        self.run_id = run_id
        self.use_ray = use_ray
        self.cached_only = cached_only  # resolve cache hits only; leave misses pending
        self.on_change = on_change or (lambda d: None)
        self.runs: dict[str, NodeRun] = {n.name: NodeRun(n) for n in plan.nodes}
        self._remote: dict[bool, Any] = {}  # Ray remote functions: in a worker of its own or not
        self._external: dict[str, dict[str, str]] = {}
        self._checked: set[str] = set()  # nodes whose external inputs passed their preflight
        if prior is not None:  # a second pass of the same run (cmd_run: cache first, then Ray)
            self._external = dict(prior._external)
            self._checked = set(prior._checked)
        self._blocked: set[str] = set()
        # nodes a concurrent run or plan took over (their attempt was fenced): name -> deadline
        # until which the driver waits for that attempt's action instead of running it again
        self._awaiting: dict[str, float] = {}

    def _ready(self) -> list[NodeRun]:
        out = []
        for r in self.runs.values():
            if r.state is not State.PENDING:
                continue
            deps = [self.runs[source_of(d)[0]] for d in r.node.inputs.values()]
            if r.node.name in self._blocked:
                continue
            if any(d.state in (State.FAILED, State.CANCELLED) for d in deps):
                r.state = State.CANCELLED
                r.error = "an input failed"
            elif all(d.state in (State.DONE, State.CACHED) for d in deps):
                out.append(r)
        return out

    def _finish(self, r: NodeRun, digest: str, metrics: dict, wall: float, state: State,
                usage: dict | None = None) -> None:
        r.state, r.digest, r.metrics, r.wall_s = state, digest, metrics, wall
        r.usage = dict(usage or {})
        for new in self.expand(r.node, lambda: self.store.materialize(digest)):
            self.runs[new.name] = NodeRun(new)
        monitor.count_node(r.node.stage, state.value)
        self._record()

    def _record(self) -> None:
        self.store.update_run(self.run_id, {name: {
            "state": r.state.value, "stage": r.node.stage, "block": r.node.block, "key": r.key,
            "outputs": r.digest, "inputs": sorted(d.split("/")[0] for d in self._inputs(r).values()), "wall_s": round(r.wall_s, 3), "attempts": r.attempts,
            "metrics": r.metrics, "error": r.error, "node_id": r.node_id,
            **({"live": r.live} if r.live else {}),
            **({"needs": monitor.needs(r.node.resources, workers_of(r.node.recipe))}
               if r.state is State.RUNNING else {}),
            **({"usage": r.usage} if r.usage else {}),
            **({"pinned": {k: dataclasses.asdict(p) for k, p in r.node.pinned.items()}}
               if r.node.pinned else {}),
            **({"started": r.started, "ended": r.ended} if r.ended is not None else {})}
            for name, r in self.runs.items()})
        self.on_change(self)

    def _inputs(self, r: NodeRun) -> dict[str, str]:
        """Input name -> digest, for the inputs that are known (all of them once ready)."""
        found = {}
        for k, ref in r.node.inputs.items():
            node, sub = source_of(ref)
            if self.runs[node].digest:
                found[k] = f"{self.runs[node].digest}/{sub}" if sub else self.runs[node].digest
        found.update(self._external.get(r.node.name, {}))
        found.update({k: p.digest for k, p in r.node.pinned.items()})
        return found

    def _start(self, r: NodeRun, inflight: dict) -> None:
        """A cache hit finishes at once; otherwise the node runs (as a Ray task or inline)."""
        if r.node.external and r.node.name not in self._external:
            # A user's dataset enters the store like any artifact (content-keyed, deduplicated
            # against the scene's image copies, immune to later edits of the folder), but only
            # once the node must run and the dataset passed the stage's checks: hashed first.
            try:
                self._external[r.node.name] = {k: tree_digest(Path(v))
                                               for k, v in r.node.external.items()}
            except BadInput as e:
                return self._reject(r, e)
        inputs = self._inputs(r)
        if r.key is None:
            r.key = node_key(r.node, {k: _keyed(v) for k, v in inputs.items()})
            if r.node.warm is not None and self.store.get_action(r.key) is None:
                # its own key missed and its earlier artifact is stored: start from that
                # (warm_start, docs/design.md §2.7), keyed by it
                r.node = warm_node(r.node, inputs, self.store.get_run)
                inputs = self._inputs(r)
                r.key = node_key(r.node, {k: _keyed(v) for k, v in inputs.items()})
        hit = self.store.get_action(r.key)
        if hit is not None:
            self._awaiting.pop(r.node.name, None)
            self._finish(r, hit["outputs"], hit.get("metrics", {}), hit.get("wall_s", 0.0),
                         State.CACHED, hit.get("usage"))
            return
        if self._awaiting.get(r.node.name, 0.0) > time.time():
            return  # another attempt holds the key: poll its action (run() sleeps meanwhile)
        self._awaiting.pop(r.node.name, None)
        if r.node.external and r.node.name not in self._checked:
            check = PREFLIGHT.get(r.node.stage)
            try:
                if check is not None:  # with the pinned earlier artifacts the stage reads too
                    pinned = {k: self.store.materialize(p.digest) for k, p in r.node.pinned.items()}
                    check(r.node.recipe, {**pinned, **{k: Path(v) for k, v in r.node.external.items()}})
            except BadInput as e:
                return self._reject(r, e)
            self._checked.add(r.node.name)
        if self.cached_only:
            self._blocked.add(r.node.name)
            return
        for k, v in r.node.external.items():
            if self.store.put_tree(Path(v)) != self._external[r.node.name][k]:
                return self._reject(r, BadInput(f"{v}: the dataset changed while the run started"))
        r.attempts += 1
        r.state = State.RUNNING
        args = (self.store.url, r.node.stage, to_dict(r.node.recipe), inputs, r.key, r.node.name,
                self.run_id)
        self._record()
        if not self.use_ray:
            self._collect(r, lambda: execute(*args))
            return
        import ray
        res = r.node.resources
        env = {"CITYWEB_NUM_CPUS": str(res.num_cpus)}
        if "CITYWEB_PROGRESS_S" in os.environ:
            env["CITYWEB_PROGRESS_S"] = os.environ["CITYWEB_PROGRESS_S"]
        opts = dict(name=r.node.name, num_cpus=res.num_cpus, num_gpus=res.num_gpus,
                    max_retries=res.max_retries, retry_exceptions=[TransientError],
                    runtime_env={"env_vars": env})
        if res.memory_gb:
            opts["memory"] = int(res.memory_gb * 2**30)
        if workers_of(r.node.recipe) > 1:
            # a group stage: the task only waits for its Ray Train workers, which take the resources;
            # they may spread over nodes only if all of them see the store's folders (execute then
            # works under the store's root, where the inputs are materialized too)
            spread = self.store.protocol == "local" and not self.store.is_node_local()
            env[GroupResources.ENV] = GroupResources(res.num_cpus, res.num_gpus, res.memory_gb,
                                                     res.max_retries, spread).to_env()
            opts.update(num_cpus=0, num_gpus=0)
            opts.pop("memory", None)
        own = r.node.stage in OWN_PROCESS
        if own not in self._remote:  # max_calls is the remote function's, not a call option
            self._remote[own] = ray.remote(max_calls=1)(execute) if own else ray.remote(execute)
        inflight[self._remote[own].options(**opts).remote(*args)] = r

    def _reject(self, r: NodeRun, e: BadInput) -> None:
        """The node's external input is bad: it fails before anything of it is stored."""
        r.state, r.error, r.bad_input = State.FAILED, _one_line(e), True
        monitor.count_node(r.node.stage, "failed")
        self._record()

    @property
    def external(self) -> dict[str, dict[str, str]]:
        """{node: {input: digest}} of the user's datasets this driver has hashed (``discard_run``
        removes those it stored)."""
        return self._external

    @property
    def complete(self) -> bool:
        return all(r.state in TERMINAL for r in self.runs.values())

    def run(self) -> dict[str, NodeRun]:
        """Submit every ready node, wait for any to finish, repeat until nothing can run."""
        inflight: dict[Any, NodeRun] = {}
        self._record()
        polled = time.time()
        while True:
            ready = self._ready()
            for r in ready:
                self._start(r, inflight)
            if inflight:
                import ray
                timeout = AWAIT_POLL_S if self._awaiting else LIVE_POLL_S
                done, _ = ray.wait(list(inflight), num_returns=1, timeout=timeout)
                if not done or time.time() - polled >= LIVE_POLL_S:
                    polled = time.time()
                    self._read_live(inflight.values())
                if not done:
                    continue
                r = inflight.pop(done[0])
                self._collect(r, lambda: ray.get(done[0]))
                self._record()
            elif self._awaiting:
                time.sleep(AWAIT_POLL_S)
            elif not ready:
                return self.runs

    def _read_live(self, running) -> None:
        """Copy the running nodes' newest published metrics into their run record."""
        try:
            live = self.store.live(self.run_id)
        except (OSError, StoreError):
            return
        changed = False
        for r in running:
            values = live.get(r.node.name)
            if values and values != r.live:
                r.live, changed = values, True
        if changed:
            self._record()
        else:
            self.on_change(self)  # the progress view redraws (elapsed time, throttled lines)

    def _collect(self, r: NodeRun, get: Callable[[], dict]) -> None:
        try:
            out = get()
        except BaseException as e:  # noqa: BLE001 - classified by the policy below
            if isinstance(e, KeyboardInterrupt):
                raise
            if isinstance(e, Fenced) or isinstance(getattr(e, "cause", None), Fenced):
                # A concurrent run (or plan) of the same node claimed it after this attempt did:
                # that one records the result, this run waits for it (never bad input).
                r.state = State.PENDING
                r.error = "waiting for a concurrent attempt of the same node"
                self._awaiting[r.node.name] = time.time() + AWAIT_S
                return
            if should_retry(e, r.attempts, r.node.resources.max_retries):
                r.state, r.live = State.PENDING, {}
                r.error = f"retrying after: {_one_line(e)}"
                return
            r.state = State.FAILED
            r.error = _one_line(e)
            r.bad_input = isinstance(e, BadInput) or isinstance(getattr(e, "cause", None), BadInput)
            if not r.bad_input:
                r.error += "\n" + "".join(traceback.format_exception(e))[-4000:]
            monitor.count_node(r.node.stage, "failed")
            return
        r.node_id, r.started, r.ended = out.get("node_id"), out.get("started"), out.get("ended")
        r.live = out.get("live") or r.live
        self._finish(r, out["digest"], out["metrics"], out["wall_s"], State.DONE, out.get("usage"))


def discard_run(store: Store, run_id: str, runs: dict[str, NodeRun],
                external: dict[str, dict[str, str]] | None = None) -> None:
    """Undo a run that failed on bad input, so that it leaves the store as it found it (docs/design.md §13).

    Removed: the run record, the action records of the nodes this run computed (state ``done``),
    the checkpoints of the nodes it started, and every object of their outputs, of those
    checkpoints and of the datasets it stored (``external``) that no other run record, action or
    checkpoint references. Cached nodes are untouched: they were there before. Caveat: an identical
    object that a concurrent run has stored but not yet recorded could go too (that run's
    ``put_action`` then fails and the node reruns); bad input normally fails before anything is
    stored at all, because a dataset is checked before it is stored (``Driver._start``).
    """
    trees: set[str] = {r.digest for r in runs.values() if r.state is State.DONE and r.digest}
    trees |= {d for ds in (external or {}).values() for d in ds.values()}
    for r in runs.values():
        if r.key and r.state is not State.CACHED:
            trees |= store.drop_checkpoints(r.key)
        if r.key and r.state is State.DONE:
            store.drop_action(r.key)
    store.delete_run(run_id)
    store.discard(trees)


def _keyed(ref: str) -> str:
    """The digest a key sees for an input reference: a folder inside an artifact is its own value."""
    digest, _, sub = ref.partition("/")
    return hash_struct(["Subtree", digest, sub]) if sub else digest


def _one_line(e: BaseException) -> str:
    cause = getattr(e, "cause", None)
    if isinstance(cause, BaseException):
        e = cause
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}" if not isinstance(e, BadInput) \
        else (text[0] if text else "bad input")
