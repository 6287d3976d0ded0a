"""The graph a run executes: nodes, their inputs, resources, and what is left out and why.

The graph is built in two steps because the block fan-out depends on the data: the static prefix
(source -> ingest -> partition) is known from the config alone; the per-block nodes are added by
``expand`` once the partition artifact exists.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from orchestrator.config import Config, Resources
from workers import lod_distill, refine, viewer_check
from workers.common import read_json

VIEWER_DIR = Path(__file__).resolve().parents[1] / "viewer"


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


@dataclass
class Plan:
    nodes: list[Node]
    left_out: list[dict[str, str]]

    def node(self, name: str) -> Node:
        return next(n for n in self.nodes if n.name == name)


def build(cfg: Config, base: Path) -> Plan:
    """The static prefix of the graph."""
    nodes: list[Node] = []
    left_out: list[dict[str, str]] = []
    res = cfg.resources
    if cfg.source.kind == "synth":
        nodes.append(Node("synth", "synth", cfg.source.synth, {}, res.synth))
        nodes.append(Node("ingest", "ingest", cfg.ingest, {"source": "synth"}, res.ingest))
    else:
        source = (base / cfg.source.path).resolve()
        nodes.append(Node("ingest", "ingest", cfg.ingest, {}, res.ingest,
                          external={"source": str(source)}))
        left_out.append({"what": "synth", "reason": f"the photos come from {source}"})
    nodes.append(Node("partition", "partition", cfg.partition, {"scene": "ingest"}, res.partition))
    return Plan(nodes, left_out)


def expand(cfg: Config, plan: Plan, done: Node, folder: Callable[[], Path]) -> list[Node]:
    """Nodes that become known once node ``done`` has produced its artifact (``folder()``).

    After the partition: one train_block per level-0 block, one lod_distill per coarse block (from
    its children), refine when blocks meet at seams, one bake per block of every level, package,
    and the browser check of the packaged scene (its input ``viewer`` is the viewer folder, so a
    viewer change reruns the check alone).
    """
    if done.stage != "partition":
        return []
    part = read_json(folder() / "partition.json", "partition")
    res = cfg.resources
    new: list[Node] = []
    for b in part["blocks"]:
        if b["level"] == 0:
            new.append(Node(f"train_block[{b['id']}]", "train_block",
                            dataclasses.replace(cfg.train, block=b["id"]),
                            {"scene": "ingest", "partition": "partition"}, res.train_block,
                            block=b["id"]))
    for n in lod_distill.lod_nodes(part):
        new.append(Node(n["name"], "lod_distill", dataclasses.replace(cfg.lod, block=n["block"]),
                        n["inputs"], res.lod_distill, block=n["block"]))
    joint, why = refine.needs_refine(part)
    if joint:
        new.append(Node("refine", "refine", cfg.refine, refine.refine_inputs(part), res.refine))
    else:
        plan.left_out.append({"what": "refine", "reason": why})
    package_inputs = {"scene": "ingest", "partition": "partition"}
    for b in part["blocks"]:
        model = f"refine/blocks/{b['id']}" if joint else refine.producer(b)
        new.append(Node(f"bake[{b['id']}]", "bake", dataclasses.replace(cfg.bake, block=b["id"]),
                        {"scene": "ingest", "partition": "partition", "submodel": model},
                        res.bake, block=b["id"]))
        package_inputs[f"block:{b['id']}"] = f"bake[{b['id']}]"
        package_inputs[f"submodel:{b['id']}"] = model  # the un-baked field: what the bake is scored against
    if joint:
        package_inputs["mlp"] = "refine"
    new.append(Node("package", "package", cfg.package, package_inputs, res.package))
    ok, why = viewer_check.available() if cfg.browser_check != "off" else (False, "browser_check: off")
    if ok:
        new.append(Node("viewer_check", "viewer_check", cfg.viewer_check, {"site": "package", "scene": "ingest"},
                        res.viewer_check, external={"viewer": str(VIEWER_DIR)}))
    else:
        plan.left_out.append({"what": "viewer_check", "reason": why})
    plan.nodes.extend(new)
    return new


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
        deps = ", ".join(f"{k}<-{v}" for k, v in {**n.inputs, **n.external}.items()) or "-"
        lines.append(f"  {n.name:<28} cpus={r.num_cpus:g} gpus={r.num_gpus:g} "
                     f"retries={r.max_retries}  inputs: {deps}")
    if partition_summary:
        lines += ["", partition_summary.rstrip()]
    lines += ["", "left out:"]
    lines += [f"  - {x['what']}: {x['reason']}" for x in plan.left_out] or ["  (nothing)"]
    return "\n".join(lines)
