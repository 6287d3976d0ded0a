"""The pipeline's stages on CUDA at toy size (skipped without a GPU; scripts/gpu_check.sh runs them).

The same tiny run as tests/test_orchestrator.py, with a coarse level so that lod_distill runs too,
in this process with ``CITYWEB_DEVICE=cuda``: train_block, lod_distill and refine train on the GPU
(their metrics say so and their peak CUDA memory is recorded), bake and package consume the GPU-
trained submodels, and the level-0 bakes stay near their trained fields.
"""

import pytest
import torch

from orchestrator.dag import State
from test_orchestrator import run_inline, tiny_config

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.mark.gpu
@pytest.mark.slow
@cuda
def test_every_stage_on_cuda(tmp_path, monkeypatch):
    monkeypatch.setenv("CITYWEB_DEVICE", "cuda")
    path = tiny_config(tmp_path, partition={"grid": [2, 1], "min_block_pixels": 2.0, "min_cameras": 2,
                                            "lod": "full"},
                       train={"steps": 40})
    runs, store = run_inline(path, "gpu")
    assert all(r.state is State.DONE for r in runs.values()), {n: r.error for n, r in runs.items() if r.error}
    trained = [n for n in runs if n.split("[")[0] in ("train_block", "lod_distill", "refine")]
    assert any(n.startswith("lod_distill") for n in trained)
    for name in trained:
        assert runs[name].metrics["device"].startswith("cuda"), name
        assert runs[name].usage.get("peak_gpu_gb", 0) > 0, name
    # a 40-step field is mostly fog; the CPU gives 17.6 and 22.3 dB for these two level-0 blocks
    for name in ("bake[L0_0_0]", "bake[L0_1_0]"):
        assert runs[name].metrics["psnr_baked_vs_trained"] > 15, name
    assert store.verify().ok

