"""What a person watching the run sees: Ray dashboard metrics, driver progress, the end table.

Workers know nothing of Ray: a training stage appends JSON lines to ``log.jsonl`` in its output
folder, and ``watch_log`` (running beside the stage inside the Ray task) turns the newest line into
``ray.util.metrics`` gauges tagged by node, which the dashboard and Prometheus show live.
"""

from __future__ import annotations

import contextlib
import json
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Metric:
    """One custom metric of the dashboard (docs/metrics.md lists them with their exported names).

    ``field`` is the key of a training log record that feeds a gauge (None for the node counter).
    """

    name: str
    kind: str            # "gauge" or "counter"
    description: str
    tags: tuple[str, ...]
    field: str | None = None

    def exported(self) -> tuple[str, ...]:
        """The names Ray's Prometheus endpoint may give this metric, canonical first.

        Ray declares every custom metric with the unit "1" and the exporter decides what that
        becomes: opentelemetry-exporter-prometheus >= 0.43 drops it (``ray_cityweb_eval_psnr``),
        0.42b0 with prometheus_client appends it (``ray_cityweb_eval_psnr_1``). Counters end in
        ``_total`` after the unit. Example: ``NODES.exported()`` ->
        ``("ray_cityweb_nodes_total", "ray_cityweb_nodes_1_total")``.
        """
        base = f"ray_{self.name}"
        end = "_total" if self.kind == "counter" else ""
        return (f"{base}{end}", f"{base}_1{end}")


STEP = Metric("cityweb_step", "gauge", "training step of a node", ("node",), "step")
LOSS = Metric("cityweb_loss", "gauge", "training loss of a node", ("node",), "loss")
PSNR = Metric("cityweb_eval_psnr", "gauge", "held-out PSNR (dB) of a node", ("node",), "psnr")
NODES = Metric("cityweb_nodes", "counter", "graph nodes finished, by outcome", ("stage", "outcome"))
METRICS = (STEP, LOSS, PSNR, NODES)
GAUGES = tuple(m for m in METRICS if m.kind == "gauge")

_RAY_METRICS: dict[str, object] = {}


def _ray_metrics():
    """Ray metric objects by name, created once per process, only when Ray is up (else None)."""
    try:
        import ray
        from ray.util import metrics
    except ImportError:
        return None
    if not ray.is_initialized():
        return None
    if not _RAY_METRICS:
        for m in METRICS:
            cls = metrics.Gauge if m.kind == "gauge" else metrics.Counter
            _RAY_METRICS[m.name] = cls(m.name, m.description, tag_keys=m.tags)
    return _RAY_METRICS


def scrape(text: str, metric: Metric, **tags: str) -> list[float]:
    """Values of ``metric`` in a Prometheus text exposition, under any of its exported names,
    from the samples whose labels include ``tags``.

    >>> scrape('ray_cityweb_eval_psnr_1{node="a",x="y"} 21.5', PSNR, node="a")
    [21.5]
    """
    names = metric.exported()
    out = []
    for line in text.splitlines():
        head, _, value = line.rpartition(" ")
        name, brace, labels = head.partition("{")
        if name not in names or (labels and not brace):
            continue
        found = dict(_LABEL.findall(labels))
        if all(found.get(k) == v for k, v in tags.items()):
            with contextlib.suppress(ValueError):
                out.append(float(value))
    return out


_LABEL = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')


def latest(record: dict) -> dict:
    """The fields of a log record that the gauges publish (numbers only)."""
    return {m.field: float(record[m.field]) for m in GAUGES
            if isinstance(record.get(m.field), (int, float)) and not isinstance(record[m.field], bool)}


def publish(node: str, values: dict) -> None:
    """Set the node's gauges from ``latest(record)`` values."""
    m = _ray_metrics()
    if m is None:
        return
    for metric in GAUGES:
        if metric.field in values:
            m[metric.name].set(values[metric.field], tags={"node": node})


def count_node(stage: str, outcome: str) -> None:
    m = _ray_metrics()
    if m is not None:
        m[NODES.name].inc(1.0, tags={"stage": stage, "outcome": outcome})


@contextlib.contextmanager
def watch_log(path: Path, node: str, every_s: float = 1.0, sink=None):
    """Tail ``path`` (JSON lines) while the body runs: publish each new record as gauges, and keep
    the newest value of every gauge in the dict this yields (the node's final values once the body
    ends). ``sink(values)`` (the store's live record) is called whenever they change; its errors
    never reach the stage, a lost update is superseded by the next."""
    stop = threading.Event()
    values: dict = {}

    def tail():
        offset = 0
        while True:
            final = stop.wait(every_s)
            try:
                with open(path, "rb") as f:
                    f.seek(offset)
                    chunk = f.read()
            except FileNotFoundError:
                chunk = b""
            complete = chunk[: chunk.rfind(b"\n") + 1]
            offset += len(complete)
            changed = False
            for line in complete.splitlines():
                try:
                    record = json.loads(line)
                except ValueError:
                    continue
                if isinstance(record, dict):
                    new = latest(record)
                    publish(node, new)
                    changed |= bool(new)
                    values.update(new)
            if changed and sink is not None:
                with contextlib.suppress(Exception):
                    sink(dict(values))
            if final:
                return

    thread = threading.Thread(target=tail, daemon=True, name=f"watch-{node}")
    thread.start()
    try:
        yield values
    finally:
        stop.set()
        thread.join(timeout=5)


class Progress:
    """One line per state change on stderr, plus a bar; cheap enough for any terminal or log."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.seen: dict[str, str] = {}
        self.t0 = time.time()

    def __call__(self, driver) -> None:
        runs = driver.runs
        for name, r in runs.items():
            state = r.state.value
            if self.seen.get(name) != state:
                self.seen[name] = state
                finished = sum(x.state.value in ("done", "cached", "failed", "cancelled")
                               for x in runs.values())
                bar = _bar(finished, len(runs))
                extra = f" ({r.error.splitlines()[0]})" if r.error and state != "running" else ""
                print(f"[{time.time() - self.t0:7.1f}s] {bar} {finished}/{len(runs)} "
                      f"{name}: {state}{extra}", file=self.stream, flush=True)


def _bar(done: int, total: int, width: int = 20) -> str:
    filled = int(width * done / max(total, 1))
    return "[" + "#" * filled + "." * (width - filled) + "]"


HEADLINE = ("psnr", "ssim", "lpips", "baked_psnr", "steps", "n_blocks", "n_images", "n_cameras")


def node_table(rows, predicted: dict[str, tuple[float, float]] | None = None) -> str:
    """One line per node of ``rows`` ((name, state, seconds, attempts, metrics, usage) each): state,
    time, attempts, headline metrics and the peak host memory measured (``usage["peak_rss_gb"]``, GB
    = 1e9 bytes); ``predicted`` (node -> (seconds, host GB), ``orchestrator.costmodel``) puts the
    cost model's prediction beside the measured time and peak RSS."""
    pred = predicted or {}
    out = [("node", "state", "time_s", "pred_s", "peak_gb", "pred_gb", "attempts", "metrics")]
    for name, state, wall, attempts, metrics, usage in rows:
        m = {k: v for k, v in (metrics or {}).items() if isinstance(v, (int, float, str))}
        keys = [k for k in HEADLINE if k in m] + [k for k in m if k not in HEADLINE]
        shown = ", ".join(f"{k}={m[k]:.4g}" if isinstance(m[k], float) else f"{k}={m[k]}"
                          for k in keys[:4])
        ps, pg = pred.get(name, (None, None))
        out.append((name, state, f"{wall:.1f}", _num(ps, ".1f"), _num((usage or {}).get("peak_rss_gb"), ".2f"),
                    _num(pg, ".2f"), str(attempts), shown))
    widths = [max(len(row[i]) for row in out) for i in range(len(out[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in out)


def summary(runs: dict, wall_s: float, predicted: dict[str, tuple[float, float]] | None = None) -> str:
    """The end-of-run table (:func:`node_table` of the driver's ``NodeRun`` s) and its totals."""
    table = node_table([(name, r.state.value, r.wall_s, r.attempts, r.metrics, r.usage)
                        for name, r in runs.items()], predicted)
    computed = sum(r.state.value == "done" for r in runs.values())
    cached = sum(r.state.value == "cached" for r in runs.values())
    failed = sum(r.state.value in ("failed", "cancelled") for r in runs.values())
    return (f"{table}\n{len(runs)} nodes: {computed} computed, {cached} cached, {failed} failed; "
            f"wall {wall_s:.1f}s")


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)
