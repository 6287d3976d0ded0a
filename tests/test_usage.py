"""Peak memory per node (orchestrator.usage) and the end table that shows it beside the prediction."""

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from orchestrator import monitor
from orchestrator.dag import State
from orchestrator.usage import PeakMemory, host_peak_bytes, reset_host_peak

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM reset is Linux's")


@linux_only
def test_peak_covers_the_span_only():
    big = np.ones(2**27)  # 1.07 GB touched: the process's lifetime peak
    del big
    with PeakMemory() as before:
        pass
    with PeakMemory() as pm:
        x = np.ones(2**25)  # 0.27 GB inside the span
        del x
    assert pm.exact and before.exact
    # the earlier 1.07 GB does not count; the 0.27 GB does
    assert pm.host_gb - before.host_gb == pytest.approx(2**25 * 8 / 1e9, rel=0.15)
    assert pm.host_gb < before.host_gb + 0.6
    assert pm.as_dict()["peak_rss_exact"] is True


@linux_only
def test_reset_lowers_the_peak_to_the_current_rss():
    big = np.ones(2**26)
    del big
    high = host_peak_bytes()
    assert reset_host_peak()
    assert host_peak_bytes() < high - 2**26 * 8 * 0.8


def test_end_table_shows_measured_beside_predicted():
    node = lambda stage, **pinned: SimpleNamespace(stage=stage, pinned=pinned)  # noqa: E731
    runs = {"train_block[L0_0_0]": SimpleNamespace(state=State.DONE, wall_s=301.5, attempts=1,
                                                   metrics={"psnr": 22.1}, usage={"peak_rss_gb": 1.234},
                                                   node=node("train_block", warm="earlier")),
            "train_block[L0_0_1]": SimpleNamespace(state=State.CACHED, wall_s=0.0, attempts=0, metrics={}, usage={},
                                                   node=node("train_block")),
            "package": SimpleNamespace(state=State.CACHED, wall_s=0.0, attempts=0, metrics={}, usage={},
                                       node=node("package"))}
    text = monitor.summary(runs, 302.0, {"train_block[L0_0_0]": (250.0, 2.5)})
    head, row, _, cached = text.splitlines()[:4]
    assert text.splitlines()[-1] == "train_block: 1 computed (1 warm-started), 1 cached"
    assert head.split()[:6] == ["node", "state", "time_s", "pred_s", "peak_gb", "pred_gb"]
    assert row.split()[:6] == ["train_block[L0_0_0]", "done", "301.5", "250.0", "1.23", "2.50"]
    assert cached.split()[:6] == ["package", "cached", "0.0", "-", "-", "-"]
