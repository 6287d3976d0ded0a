"""The graph a run executes: nodes, their inputs, resources, and what is left out and why.

The graph is built in two steps because the block fan-out depends on the data: the static prefix
(source [-> sfm] -> ingest -> partition) is known from the config alone (and, with a pinned frame,
an earlier run of the store: :func:`resolve_frame`); the per-block nodes are added by ``expand``
once the partition artifact exists.

This module is the one place that names nodes (:data:`STAGES`, :func:`node_name`) and knows which
stage feeds which (:func:`lod_nodes`, :func:`needs_refine`, :func:`refine_inputs`,
:func:`submodel_ref`); the cost model and the report ask it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from orchestrator.config import Config, Resources
from orchestrator.store import Store, StoreError, is_plan_record, run_config_name
from workers import gather, viewer_check
from workers.common import BadInput, read_json

VIEWER_DIR = Path(__file__).resolve().parents[1] / "viewer"

#: The stages in pipeline order; each names its module in workers/ and the nodes of that stage.
STAGES = ("synth", "sfm", "ingest", "partition", "gather", "train_block", "lod_distill", "refine", "bake",
          "package", "viewer_check")
SYNTH, SFM, INGEST, PARTITION, GATHER, TRAIN_BLOCK, LOD_DISTILL, REFINE, BAKE, PACKAGE, VIEWER_CHECK = STAGES


def node_name(stage: str, block: str | None = None) -> str:
    """A node's name: the stage's name, and for a per-block stage the block id in brackets
    (``train_block[L0_0_0]``)."""
    return stage if block is None else f"{stage}[{block}]"


@dataclass(frozen=True)
class Pinned:
    """An input that an earlier run of the store produced (``ingest.frame_from``): the output tree
    ``digest`` of node ``node`` of run ``run_id``, already stored, keyed by its content like any
    input (docs/design.md §2.6)."""

    run_id: str
    node: str
    digest: str


@dataclass
class Node:
    """One stage instance: ``stage`` names the module in workers/, ``inputs`` map an input name to
    the name of the node that produces it (or, for ``source``, a literal folder)."""

    name: str
    stage: str
    recipe: Any
    inputs: dict[str, str]
    resources: Resources
    block: str | None = None
    external: dict[str, str] = field(default_factory=dict)  # input name -> local folder
    pinned: dict[str, Pinned] = field(default_factory=dict)  # input name -> an earlier run's artifact
    warm: Pinned | None = None  # warm_start: the earlier artifact to start from on a cache miss


@dataclass
class Plan:
    nodes: list[Node]
    left_out: list[dict[str, str]]
    warm: dict[str, Pinned] = field(default_factory=dict)  # node name -> its newest earlier artifact
    earlier_data: dict[str, Pinned] = field(default_factory=dict)  # gather node -> the frame run's output

    def node(self, name: str) -> Node:
        return next(n for n in self.nodes if n.name == name)


#: what a pinned frame gives: node -> (its input name, the node of the earlier run that made it)
PIN_INPUTS = {INGEST: ("frame", INGEST), PARTITION: ("grid", PARTITION)}


def succeeded_runs(store: Store, name: str) -> list[dict]:
    """The store's succeeded runs (not plans) of config name ``name``, oldest first: what
    ``frame_from: latest``, warm starts and ``plan``'s reasons look back at."""
    return [r for r in store.list_runs() if not is_plan_record(r) and r.get("state") == "succeeded"
            and run_config_name(r) == name]


def resolve_frame(cfg: Config, store: Store) -> dict[str, Pinned]:
    """``ingest.frame_from`` as the pinned inputs {input name: Pinned} (empty when unset), and per
    ``gather[<id>]`` node of that run its output still stored ({node name: Pinned}: the block's
    earlier data, which a gather keeps when the block's own content is as it was).

    ``latest`` is the newest succeeded run of the config's name, else the run id given, which must
    exist, have succeeded and belong to this config name (one-line ``BadInput`` otherwise). A run
    that was itself pinned passes on its own pins: the frame is the one the first run found and the
    grid that run's partition, so a rerun of a pinned config keys its nodes as the previous one did.
    """
    want = cfg.ingest.frame_from
    if want is None:
        return {}
    where = f"ingest.frame_from: {want}"
    if want == "latest":
        runs = succeeded_runs(store, cfg.name)
        if not runs:
            raise BadInput(f"{where}: the store {store.url} has no succeeded run of {cfg.name!r}")
        rec = runs[-1]
    else:
        try:
            rec = store.get_run(want)
        except (StoreError, ValueError):
            raise BadInput(f"{where}: no such run in the store {store.url}") from None
        if is_plan_record(rec):
            raise BadInput(f"{where}: that is a plan's record, not a run")
        if run_config_name(rec) != cfg.name:
            raise BadInput(f"{where}: that run is of config {run_config_name(rec)!r}, not {cfg.name!r} "
                           "(a frame is pinned within one config name)")
        if rec.get("state") != "succeeded":
            raise BadInput(f"{where}: that run {rec.get('state', 'has no state')}, expected a succeeded run")
    pins = {}
    for node, (name, made_by) in PIN_INPUTS.items():
        rec_node = rec.get("nodes", {}).get(node) or {}
        earlier = (rec_node.get("pinned") or {}).get(name)
        pin = Pinned(**earlier) if earlier else Pinned(rec["run_id"], made_by, rec_node.get("outputs") or "")
        try:
            store.open_tree(pin.digest)
        except (StoreError, ValueError):
            raise BadInput(f"{where}: the {made_by} output of run {pin.run_id} is not in the store (none "
                           "recorded, or collected by gc: name a run to keep it)") from None
        pins[name] = pin
    for node, n in sorted((rec.get("nodes") or {}).items()):  # each block's data in that run (§2.7)
        if n.get("stage") == GATHER and n.get("outputs"):
            try:
                store.open_tree(n["outputs"])
            except (StoreError, ValueError):
                continue  # collected: that block's data is gathered afresh
            pins[node] = Pinned(rec["run_id"], node, n["outputs"])
    return pins


def resolve_warm(cfg: Config, store: Store) -> dict[str, Pinned]:
    """Warm starts (docs/design.md §2.7) as {node name: Pinned}: with ``train.warm_start``, per
    ``train_block[<id>]`` the submodel that node made in the newest succeeded run of this config
    name that has one still stored; with ``refine.warm_start``, for ``refine`` that run's model set.
    Used only where the node's own key misses (:func:`warm_node`)."""
    stages = {s for s, on in ((TRAIN_BLOCK, cfg.train.warm_start), (REFINE, cfg.refine.warm_start)) if on}
    if not stages:
        return {}
    found: dict[str, Pinned] = {}
    for rec in reversed(succeeded_runs(store, cfg.name)):
        for name, n in (rec.get("nodes") or {}).items():
            if n.get("stage") not in stages or name in found or not n.get("outputs"):
                continue
            try:
                store.open_tree(n["outputs"])
            except (StoreError, ValueError):
                continue
            found[name] = Pinned(rec["run_id"], name, n["outputs"])
    return found


def warm_node(node: Node, digests: dict[str, str], earlier: Callable[[str], dict]) -> Node:
    """The warm-started form of a node whose own key missed (pure but for ``earlier``, run id ->
    that run's record): its earlier artifact as a pinned input and its warm steps, so its key says
    both. ``digests``: the node's input digests by input name.

    - train_block: input ``warm`` (the block's earlier submodel) and, when that run gathered the
      block, ``warm_data`` (the data it trained on: which photos are fresh), ``steps`` = ``warm_steps``,
      ``fresh_share`` = ``warm_fresh_share``;
    - refine: input ``earlier`` (the earlier model set), ``frozen`` = the blocks whose ``model:<id>``
      input is the artifact that run refined (their producer's output then), ``steps`` =
      ``warm_steps`` (0 when every block is frozen), no phase 1.

    >>> from orchestrator.config import Resources
    >>> from workers.train_block import Recipe
    >>> n = Node("train_block[L0_0_0]", TRAIN_BLOCK, Recipe(block="L0_0_0", steps=900, warm_steps=200),
    ...          {"data": "gather[L0_0_0]"}, Resources(), "L0_0_0", warm=Pinned("r1", "train_block[L0_0_0]", "ab" * 32))
    >>> w = warm_node(n, {"data": "cd" * 32}, lambda run_id: {})
    >>> w.recipe.steps, w.recipe.fresh_share, sorted(w.pinned), w.warm
    (200, 0.5, ['warm'], None)
    >>> rec = {"nodes": {"gather[L0_0_0]": {"outputs": "ef" * 32}}}
    >>> w = warm_node(n, {"data": "cd" * 32}, lambda run_id: rec)
    >>> sorted(w.pinned), w.pinned["warm_data"].node
    (['warm', 'warm_data'], 'gather[L0_0_0]')
    """
    assert node.warm is not None
    r = node.recipe
    extra: dict[str, Pinned] = {}
    if node.stage == REFINE:
        before = earlier(node.warm.run_id).get("nodes", {})
        frozen = tuple(sorted(
            k[len("model:"):] for k, ref in node.inputs.items() if k.startswith("model:")
            and (before.get(source_of(ref)[0]) or {}).get("outputs") == digests.get(k)))
        n_models = sum(k.startswith("model:") for k in node.inputs)
        recipe = dataclasses.replace(r, frozen=frozen, mlp_steps=0,
                                     steps=0 if len(frozen) == n_models else r.warm_steps)
        name = "earlier"
    else:
        recipe, name = dataclasses.replace(r, steps=r.warm_steps, fresh_share=r.warm_fresh_share), "warm"
        gathered = (earlier(node.warm.run_id).get("nodes", {}).get(node_name(GATHER, node.block)) or {}).get("outputs")
        if gathered:
            extra = {"warm_data": Pinned(node.warm.run_id, node_name(GATHER, node.block), gathered)}
    return dataclasses.replace(node, recipe=recipe, pinned={**node.pinned, name: node.warm, **extra}, warm=None)


def build(cfg: Config, base: Path, frame: dict[str, Pinned] | None = None) -> Plan:
    """The static prefix of the graph; ``frame``: the pinned inputs of :func:`resolve_frame`, which
    the ingest and partition nodes then read (``cfg.ingest.frame_from`` unresolved without them:
    the ingest task refuses to run)."""
    nodes: list[Node] = []
    left_out: list[dict[str, str]] = []
    res = cfg.resources
    if cfg.source.kind == "synth":
        nodes.append(Node(node_name(SYNTH), SYNTH, cfg.source.synth, {}, res.synth))
        nodes.append(Node(node_name(INGEST), INGEST, cfg.ingest, {"source": node_name(SYNTH)}, res.ingest))
    elif cfg.source.kind == "images":  # photos without poses: structure from motion first
        source = (base / cfg.source.path).resolve()
        nodes.append(Node(node_name(SFM), SFM, cfg.source.sfm, {}, res.sfm, external={"source": str(source)}))
        nodes.append(Node(node_name(INGEST), INGEST, cfg.ingest, {"source": node_name(SFM)}, res.ingest))
        left_out.append({"what": SYNTH, "reason": f"the photos come from {source} (posed by sfm)"})
    else:
        source = (base / cfg.source.path).resolve()
        nodes.append(Node(node_name(INGEST), INGEST, cfg.ingest, {}, res.ingest,
                          external={"source": str(source)}))
        left_out.append({"what": SYNTH, "reason": f"the photos come from {source}"})
    nodes.append(Node(node_name(PARTITION), PARTITION, cfg.partition, {"scene": node_name(INGEST)}, res.partition))
    for n in nodes:
        if frame and n.stage in PIN_INPUTS:
            name = PIN_INPUTS[n.stage][0]
            n.pinned[name] = frame[name]
    earlier = {k: v for k, v in (frame or {}).items() if k.startswith(f"{GATHER}[")}
    return Plan(nodes, left_out, earlier_data=earlier)


# ------------------------------------------------------------------ which stage feeds which


def partition_blocks(partition: Any) -> list[dict]:
    """Blocks as dicts ({id, level, children, ...}) from a Partition, a partition.json dict or a folder."""
    if isinstance(partition, (str, Path)):
        partition = read_json(Path(partition) / "partition.json", "partition.json")
    if isinstance(partition, dict):
        return [dict(b) for b in partition.get("blocks", [])]
    return [{"id": b.id, "level": int(b.level), "children": list(b.children), "parent": b.parent}
            for b in partition.blocks]


def _scene_inputs() -> dict[str, str]:
    """The inputs every per-block stage starts from: the ingested scene and the partition."""
    return {"scene": node_name(INGEST), "partition": node_name(PARTITION)}


def submodel_producer(block: dict) -> str:
    """The node that trains a block's submodel: train_block[<id>] (level 0) or lod_distill[<id>]."""
    return node_name(TRAIN_BLOCK if int(block["level"]) == 0 else LOD_DISTILL, block["id"])


def coarse_blocks(partition: Any) -> list[dict]:
    """Coarse blocks (level >= 1) of a partition (a Partition, partition.json dict or folder), level by
    level, each ``{"id", "level", "children"}``: the order in which they can be distilled. Empty for a
    one-level partition (the partition decides which levels a scene needs)."""
    out = [{"id": b["id"], "level": int(b["level"]), "children": list(b.get("children", []))}
           for b in partition_blocks(partition) if int(b["level"]) >= 1]
    return sorted(out, key=lambda b: (b["level"], b["id"]))


def lod_nodes(partition: Any) -> list[dict]:
    """The lod_distill nodes: ``{"name": "lod_distill[<id>]", "block", "level", "inputs"}`` with
    ``inputs``: input name -> producing node (``scene`` <- ingest, ``partition`` <- partition,
    ``child:<cid>`` <- train_block[<cid>] or lod_distill[<cid>])."""
    levels = {b["id"]: int(b["level"]) for b in partition_blocks(partition)}
    nodes = []
    for b in coarse_blocks(partition):
        inputs = _scene_inputs()
        for c in b["children"]:
            inputs[f"child:{c}"] = submodel_producer({"id": c, "level": levels.get(c, b["level"] - 1)})
        nodes.append({"name": node_name(LOD_DISTILL, b["id"]), "block": b["id"], "level": b["level"],
                      "inputs": inputs})
    return nodes


def needs_refine(partition: Any) -> tuple[bool, str]:
    """Whether the scene needs the joint stage, and why (pure).

    Joint refinement makes blocks agree where they meet and gives every block one shared MLP; a
    partition with at most one block per level has no seam and no compositing."""
    blocks = partition_blocks(partition)
    per_level: dict[int, int] = {}
    for b in blocks:
        per_level[int(b["level"])] = per_level.get(int(b["level"]), 0) + 1
    if not blocks:
        return False, "the partition has no blocks"
    if max(per_level.values()) <= 1:
        if len(blocks) == 1:
            return False, "the scene fits one block: no compositing, no joint refinement"
        return False, "one block per level: no seams to refine"
    n0 = per_level.get(0, 0)
    return True, (f"{n0} level-0 blocks meet at seams; {len(blocks)} submodels over {len(per_level)} "
                  f"level{'s' if len(per_level) != 1 else ''} share one deferred MLP")


def refine_inputs(partition: Any) -> dict[str, str]:
    """Inputs of the refine node: input name -> producing node (``scene``/``partition`` included)."""
    out = _scene_inputs()
    for b in partition_blocks(partition):
        out[f"model:{b['id']}"] = submodel_producer(b)
    return out


def submodel_ref(block: dict, refined: bool) -> str:
    """The input reference of a block's final submodel (what its bake reads and package scores the
    bake against): its folder in the refine node's model set when the scene is refined, else the
    node that trained it."""
    return f"{node_name(REFINE)}/blocks/{block['id']}" if refined else submodel_producer(block)


def expand(cfg: Config, plan: Plan, done: Node, folder: Callable[[], Path]) -> list[Node]:
    """Nodes that become known once node ``done`` has produced its artifact (``folder()``).

    After the partition: per level-0 block a gather (its data) and a train_block (from that data
    alone, so a block that new photos do not see keeps its key), one lod_distill per coarse block (from
    its children), refine when blocks meet at seams, one bake per block of every level, package,
    and the browser check of the packaged scene (its input ``viewer`` is the viewer folder, so a
    viewer change reruns the check alone).
    """
    if done.stage != PARTITION:
        return []
    part = read_json(folder() / "partition.json", "partition")
    res = cfg.resources
    new: list[Node] = []
    level0 = [b["id"] for b in part["blocks"] if b["level"] == 0]
    for bid in level0:  # the block's data first, so that its training is keyed by that alone
        g = Node(node_name(GATHER, bid), GATHER, gather.from_train(cfg.train, bid), _scene_inputs(),
                 res.gather, block=bid)
        if g.name in plan.earlier_data:  # a pinned frame: the block's data in that run
            g.pinned["earlier"] = plan.earlier_data[g.name]
        new.append(g)
    for bid in level0:
        new.append(Node(node_name(TRAIN_BLOCK, bid), TRAIN_BLOCK, dataclasses.replace(cfg.train, block=bid),
                        {"data": node_name(GATHER, bid)}, res.train_block, block=bid,
                        warm=plan.warm.get(node_name(TRAIN_BLOCK, bid))))
    for n in lod_nodes(part):
        new.append(Node(n["name"], LOD_DISTILL, dataclasses.replace(cfg.lod, block=n["block"]),
                        n["inputs"], res.lod_distill, block=n["block"]))
    joint, why = needs_refine(part)
    if joint:
        new.append(Node(node_name(REFINE), REFINE, cfg.refine, refine_inputs(part), res.refine,
                        warm=plan.warm.get(node_name(REFINE))))
    else:
        plan.left_out.append({"what": REFINE, "reason": why})
    package_inputs = _scene_inputs()
    for b in part["blocks"]:
        model = submodel_ref(b, joint)
        new.append(Node(node_name(BAKE, b["id"]), BAKE, dataclasses.replace(cfg.bake, block=b["id"]),
                        {**_scene_inputs(), "submodel": model}, res.bake, block=b["id"]))
        package_inputs[f"block:{b['id']}"] = node_name(BAKE, b["id"])
        package_inputs[f"submodel:{b['id']}"] = model  # the un-baked field: what the bake is scored against
    if joint:
        package_inputs["mlp"] = node_name(REFINE)
    new.append(Node(node_name(PACKAGE), PACKAGE, cfg.package, package_inputs, res.package))
    ok, why = viewer_check.available() if cfg.browser_check != "off" else (False, "browser_check: off")
    if ok:
        new.append(Node(node_name(VIEWER_CHECK), VIEWER_CHECK, cfg.viewer_check,
                        {"site": node_name(PACKAGE), "scene": node_name(INGEST)},
                        res.viewer_check, external={"viewer": str(VIEWER_DIR)}))
    else:
        plan.left_out.append({"what": VIEWER_CHECK, "reason": why})
    plan.nodes.extend(new)
    return new


def data_changes(now: dict, before: dict | None, pinned: bool) -> str:
    """Why a level-0 block's gathered data (``data.json``, docs/architecture.md) differs from an
    earlier run's (``before``; None: no earlier run gathered it), in words (pure). ``pinned``: this
    run keeps an earlier frame (``ingest.frame_from``); without it every pose may move.

    >>> cam = lambda n, x=0.0: {"name": n, "c2w": [[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0]]}
    >>> data_changes({"cameras": [cam("a"), cam("b"), cam("n1")], "eval_views": []},
    ...              {"cameras": [cam("a"), cam("b")], "eval_views": []}, True)
    '1 new photo sees it (n1)'
    >>> data_changes({"cameras": [cam("a", 1.0)], "eval_views": []}, {"cameras": [cam("a")], "eval_views": []}, False)
    'every photo moved (1 of 1): the frame is not pinned (ingest.frame_from), so new photos move the frame and the grid'
    """
    if before is None:
        return "no earlier run of this config gathered it"
    why = []
    was, now_block = before.get("block") or {}, now.get("block") or {}
    parts = [what for keys, what in ((("cell",), "cell"), (("z_range",), "z range"), (("center", "scale"), "local frame"))
             if any(was.get(k) != now_block.get(k) for k in keys)]
    if parts:
        why.append(f"its {' and '.join(parts)} moved")
    for key, what in (("cameras", "photo"), ("eval_views", "held-out photo")):
        a = {c["name"]: c for c in before.get(key, [])}
        b = {c["name"]: c for c in now.get(key, [])}
        new, gone = sorted(set(b) - set(a)), sorted(set(a) - set(b))
        moved = sorted(n for n in set(a) & set(b) if a[n] != b[n])
        if new:
            why.append(f"{len(new)} new {what}{'s' if len(new) > 1 else ''} see{'' if len(new) > 1 else 's'} it "
                       f"({_names(new)})")
        if gone:
            why.append(f"{len(gone)} {what}{'s' if len(gone) > 1 else ''} no longer see{'' if len(gone) > 1 else 's'} "
                       f"it ({_names(gone)})")
        if moved and len(moved) == len(a) and not pinned:
            why.append(f"every {what} moved ({len(moved)} of {len(a)}): the frame is not pinned "
                       "(ingest.frame_from), so new photos move the frame and the grid")
        elif moved:
            why.append(f"{len(moved)} {what}{'s' if len(moved) > 1 else ''} moved ({_names(moved)})")
    if not why:
        why.append("the same photos and poses; its pixels, sparse depth targets or prior changed (new sparse "
                   "points, or photos re-shot under the same names)")
    return "; ".join(why)


def _names(names: list[str], most: int = 4) -> str:
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def source_of(ref: str) -> tuple[str, str]:
    """An input reference is a node name, optionally followed by a path inside its artifact:
    ``refine/blocks/L0_0_0`` is the folder ``blocks/L0_0_0`` of the refine node's output."""
    node, _, sub = ref.partition("/")
    return node, sub


def describe(plan: Plan, partition_summary: str | None = None) -> str:
    """What ``python -m orchestrator plan`` prints."""
    lines = ["stages:"]
    for n in plan.nodes:
        r = n.resources
        pins = {k: f"{p.node}@{p.run_id}" for k, p in n.pinned.items()}
        deps = ", ".join(f"{k}<-{v}" for k, v in {**n.inputs, **n.external, **pins}.items()) or "-"
        lines.append(f"  {n.name:<28} cpus={r.num_cpus:g} gpus={r.num_gpus:g} "
                     f"retries={r.max_retries}  inputs: {deps}")
    if partition_summary:
        lines += ["", partition_summary.rstrip()]
    lines += ["", "left out:"]
    lines += [f"  - {x['what']}: {x['reason']}" for x in plan.left_out] or ["  (nothing)"]
    return "\n".join(lines)
