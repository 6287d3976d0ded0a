"""What a node used: its peak host memory (RSS) and, on CUDA, its peak GPU memory.

A Ray worker process outlives its tasks, so the process's lifetime peak (``ru_maxrss``) would
charge a node with whatever an earlier task on the same worker held. On Linux, writing ``5`` to
``/proc/self/clear_refs`` resets the peak (``VmHWM`` in ``/proc/self/status``) to the current RSS,
so :class:`PeakMemory` measures exactly the span it wraps (the stage body, its inputs loaded, the
Python runtime and the imported libraries included: what the task needs from its node). Where the
reset is not available (not Linux, a read-only /proc) the lifetime peak is reported and
``exact`` says so. CUDA: ``torch.cuda.reset_peak_memory_stats`` / ``max_memory_allocated``, the
tensors' bytes (the caching allocator reserves somewhat more, the CUDA context ~0.5 GB besides).

Example: ``with PeakMemory() as pm: x = numpy.ones(2**27)`` gives ``pm.host_gb`` about 1.07 +
the RSS before (a 1 GiB array of float64 touched page by page).
"""

from __future__ import annotations

import resource
import sys
from pathlib import Path

GB = 1e9
_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _vm_kib(field: str) -> int | None:
    """``field`` (``VmHWM``, ``VmRSS``) of /proc/self/status in KiB, or None off Linux."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def reset_host_peak() -> bool:
    """Reset this process's peak RSS to its current RSS; True when that worked."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return _vm_kib("VmHWM") is not None


def host_peak_bytes() -> int:
    """The peak RSS since the last reset (or the process's start): ``VmHWM``, else ``ru_maxrss``
    (KiB on Linux, bytes on macOS)."""
    kib = _vm_kib("VmHWM")
    if kib is not None:
        return kib * 1024
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


class PeakMemory:
    """Context manager: ``host_gb`` (peak RSS over the span, GB = 1e9 bytes), ``gpu_gb`` (peak
    CUDA tensor bytes, None without CUDA), ``exact`` (False when the host peak could not be reset
    and is the process's lifetime peak)."""

    def __init__(self):
        self.host_gb: float = 0.0
        self.gpu_gb: float | None = None
        self.exact = False
        self._cuda = None  # the torch module while CUDA is in use (torch is never imported here)

    def __enter__(self) -> "PeakMemory":
        self.exact = reset_host_peak()
        torch = sys.modules.get("torch")
        if torch is not None and torch.cuda.is_available():
            self._cuda = torch
            torch.cuda.reset_peak_memory_stats()
        return self

    def __exit__(self, *exc) -> None:
        self.host_gb = host_peak_bytes() / GB
        if self._cuda is not None:
            self.gpu_gb = self._cuda.cuda.max_memory_allocated() / GB

    def as_dict(self) -> dict:
        """What the run record and the action record keep (``usage``)."""
        out = {"peak_rss_gb": round(self.host_gb, 4), "peak_rss_exact": self.exact}
        if self.gpu_gb is not None:
            out["peak_gpu_gb"] = round(self.gpu_gb, 4)
        return out
