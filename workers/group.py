"""A stage's blocks split over the workers of one Ray Train group (docs/design.md §7.3).

Joint refinement must see every block at once; at campus scale no single device holds them. After
NeRF-XL (arXiv 2404.16221), each worker owns a disjoint subset of the submodels (their fields and
optimizer state) and renders only its own blocks' segments of a ray batch that every worker draws
alike; the per-block renders (colour, features, alpha, optical depth: a few floats per ray and
block) are exchanged, and every worker blends the whole cut and runs the shared MLP on it.

- :func:`assign`: which worker owns which block, balanced (pure; tested without a cluster).
- :class:`Group`: this process's rank in the group and the exchange (:meth:`Group.gather_renders`),
  whose backward is exact without communication: every worker computes the same loss from the same
  gathered renders, so the gradient it holds for its own blocks' renders is the single-process one.
- :func:`launch`: run a function on N workers with Ray Train's ``TorchTrainer`` (gloo on CPU,
  NCCL on CUDA), restarted whole by its failure config when a worker dies, with the per-worker
  resources the orchestrator passes (``workers.common.GroupResources``).

A group of one worker is the plain process (:meth:`Group.single`): no torch.distributed at all.
"""

from __future__ import annotations

import os
import resource
import tempfile
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import torch

from workers.common import GroupResources

__all__ = ["assign", "Group", "launch", "peak_rss_gb"]


def assign(loads: Sequence[float], n_workers: int) -> list[int]:
    """Worker of each item: longest processing time first (largest load to the least loaded
    worker, ties to the lower rank), so no worker carries more than 4/3 of the optimum.

    Loads [5, 4, 3, 3, 1] on 2 workers: 5 -> 0, 4 -> 1, 3 -> 1, 3 -> 0, 1 -> 1 (totals 8 and 8):
    [0, 1, 1, 0, 1]."""
    if n_workers < 1:
        raise ValueError(f"n_workers must be >= 1, got {n_workers}")
    total = [0.0] * n_workers
    owner = [0] * len(loads)
    for i in sorted(range(len(loads)), key=lambda i: (-float(loads[i]), i)):
        w = min(range(n_workers), key=lambda r: (total[r], r))
        owner[i] = w
        total[w] += float(loads[i])
    return owner


def peak_rss_gb() -> float:
    """This process's lifetime peak RSS (GB = 1e9 bytes). A Ray Train worker is a fresh actor
    process per group, so its lifetime is the stage's span."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


class _Exchange(torch.autograd.Function):
    """All-gather of (R, K_own, C) renders into (R, K, C) in cut order; backward: this worker's slice
    of the incoming gradient (every worker computes the same loss from the gathered tensor)."""

    @staticmethod
    def forward(ctx, local, positions, k_total, rank):
        import torch.distributed as dist

        r, _, c = local.shape
        kmax = max(len(p) for p in positions)
        pad = local.new_zeros(r, kmax, c)
        pad[:, :local.shape[1]] = local
        bufs = [torch.empty_like(pad) for _ in positions]
        dist.all_gather(bufs, pad)
        full = local.new_zeros(r, k_total, c)
        for buf, pos in zip(bufs, positions):
            if pos:
                full[:, pos] = buf[:, :len(pos)]
        ctx.own = positions[rank]
        return full

    @staticmethod
    def backward(ctx, grad):
        return grad[:, ctx.own], None, None, None


@dataclass
class Group:
    """This process's place in a group of ``world`` workers (``rank``), on ``device``; ``bytes_sent``
    counts what this worker has contributed to exchanges (the others receive it)."""

    rank: int = 0
    world: int = 1
    device: Any = "cpu"
    bytes_sent: int = 0

    @classmethod
    def single(cls, device="cpu") -> "Group":
        return cls(0, 1, device)

    @classmethod
    def current(cls) -> "Group":
        """The group of the Ray Train worker this runs in (its process group already set up)."""
        import ray.train
        import ray.train.torch

        ctx = ray.train.get_context()
        return cls(ctx.get_world_rank(), ctx.get_world_size(), ray.train.torch.get_device())

    @property
    def lead(self) -> bool:
        """The worker that writes the shared outputs (log, shared MLP, model-set record)."""
        return self.rank == 0

    def gather_renders(self, br, positions: list[list[int]], k_total: int):
        """The whole cut's ``citymath.composite.BlockRenders`` from this worker's ``br`` (its blocks,
        at cut positions ``positions[rank]``; ``positions[w]`` those of worker w): one all-gather of
        colours, alphas and optical depths (differentiable, see the module doc) and one of the first
        sample t (float64, no gradient); ``n_samples``: this worker's."""
        from citymath.composite import BlockRenders

        if self.world == 1:
            return br
        packed = torch.cat([br.colours, br.alphas[..., None], br.tau[..., None]], dim=2)
        full = _Exchange.apply(packed, positions, k_total, self.rank)
        first = _Exchange.apply(br.first_t[..., None], positions, k_total, self.rank)[..., 0]
        kmax = max(len(p) for p in positions)  # every worker's share is padded to the largest
        self.bytes_sent += packed.shape[0] * kmax * (packed.shape[2] * packed.element_size() + 8)
        # n_samples stays this worker's: no stage reads the group's total, and a sum would cost a
        # collective per step
        return BlockRenders(full[..., :8], full[..., 8], full[..., 9], first, br.n_samples)

    def all_reduce(self, t: torch.Tensor, average: bool = False) -> torch.Tensor:
        """Sum (or mean) of ``t`` over the group, in place."""
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(t)
            if average:
                t /= self.world
        return t

    def average_grads(self, params: Sequence[torch.Tensor]) -> None:
        """Mean gradient of replicated parameters over the group (missing gradients count as zero,
        so every worker joins the same collectives)."""
        if self.world == 1:
            return
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            self.all_reduce(p.grad, average=True)

    def gather_objects(self, obj) -> list:
        """``obj`` of every worker, by rank (JSON-able values)."""
        if self.world == 1:
            return [obj]
        import torch.distributed as dist

        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def broadcast(self, tensors: Sequence[torch.Tensor], src: int) -> None:
        """Overwrite ``tensors`` on every worker with worker ``src``'s."""
        if self.world == 1:
            return
        import torch.distributed as dist

        for t in tensors:
            dist.broadcast(t.data, src)


def launch(fn: Callable[[dict], None], config: dict, workers: int, res: GroupResources, name: str) -> None:
    """Run ``fn(config)`` on ``workers`` Ray Train workers (``TorchTrainer``: gloo on CPU, NCCL on
    CUDA; the process group is up when ``fn`` starts), ``res`` per worker; ``fn`` writes what it
    returns (Ray Train v2 keeps only metrics attached to its own checkpoints). A dead worker
    restarts the whole group, up to ``res.max_failures`` times, and ``fn`` resumes from its own
    checkpoints; a group that still fails raises Ray Train's error. Starts a local Ray when none is
    connected."""
    import shutil

    import ray
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS") or "local", include_dashboard=False,
                 log_to_driver=False)
    per_worker = {"CPU": res.num_cpus}
    if res.num_gpus:
        per_worker["GPU"] = res.num_gpus
    if res.memory_gb:
        per_worker["memory"] = int(res.memory_gb * 2**30)
    runs = tempfile.mkdtemp(prefix="cityweb-train-")  # Ray Train's run state: nothing of ours
    try:
        trainer = TorchTrainer(
            fn, train_loop_config=config,
            torch_config=TorchConfig(backend="nccl" if res.num_gpus else "gloo"),
            scaling_config=ScalingConfig(num_workers=workers, use_gpu=bool(res.num_gpus),
                                         resources_per_worker=per_worker,
                                         placement_strategy="PACK" if res.spread else "STRICT_PACK"),
            run_config=RunConfig(name=name, storage_path=runs,
                                 failure_config=FailureConfig(max_failures=res.max_failures)))
        result = trainer.fit()
    finally:
        shutil.rmtree(runs, ignore_errors=True)
    if result.error is not None:
        raise result.error
