"""What a person watching the run sees: Ray dashboard metrics, driver progress, the end table.

Workers know nothing of Ray: a training stage appends JSON lines to ``log.jsonl`` in its output
folder, and ``watch_log`` (running beside the stage inside the Ray task) turns the newest line into
``ray.util.metrics`` gauges tagged by node, which the dashboard and Prometheus show live.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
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


#: what a node's live record keeps from its log lines (docs/metrics.md, "The live view"): the
#: gauges' fields, and the progress lines' total steps, throughput and ETA (workers.submodel.Heartbeat)
LIVE_FIELDS = ("step", "steps", "loss", "psnr", "rays_per_s", "eta_s", "wall_s", "phase")
#: log keys that hold a stage's held-out PSNR (refine's evaluation names it after the level)
PSNR_KEYS = ("psnr", "l0_psnr")


def latest(record: dict) -> dict:
    """The numeric fields of a log record that the live view and the gauges take
    (:data:`LIVE_FIELDS`; ``psnr`` also from ``l0_psnr``).

    >>> latest({"event": "eval", "step": 300, "l0_psnr": 22.5, "tag": "after"})
    {'step': 300.0, 'psnr': 22.5}"""
    def number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    out = {k: float(record[k]) for k in LIVE_FIELDS if k != "psnr" and number(record.get(k))}
    psnr = next((record[k] for k in PSNR_KEYS if number(record.get(k))), None)
    if psnr is not None:
        out["psnr"] = float(psnr)
    return out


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
def watch_log(path: Path, node: str, every_s: float = 1.0, sink=None, initial: dict | None = None):
    """Tail ``path`` (JSON lines) while the body runs: publish each new record as gauges, and keep
    the newest value of every :data:`LIVE_FIELDS` in the dict this yields (the node's final values
    once the body ends), which starts as ``initial`` (the task's ``started`` time). ``sink(values)``
    (the store's live record) is called at once (with ``initial``) and whenever they change; its errors never reach
    the stage, a lost update is superseded by the next."""
    stop = threading.Event()
    values: dict = dict(initial or {})
    if sink is not None and values:
        with contextlib.suppress(Exception):
            sink(dict(values))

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


def needs(res, workers: int = 1) -> str:
    """What a node's task asks Ray for (``plan.Resources``; a group stage's ``workers`` each ask
    for them), as the live view says it: ``needs(Resources(num_cpus=1))`` -> ``"1 CPU"``; with
    ``num_gpus=1, memory_gb=8`` -> ``"1 CPU, 1 GPU, 8 GiB"``; 2 workers of 1 CPU -> ``"2 x 1 CPU"``."""
    parts = [f"{res.num_cpus:g} CPU"]
    if res.num_gpus:
        parts.append(f"{res.num_gpus:g} GPU")
    if res.memory_gb:
        parts.append(f"{res.memory_gb:g} GiB")
    return (f"{workers} x " if workers > 1 else "") + ", ".join(parts)


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 600 else f"{s / 60:.1f} min"


def activity(state: str, live: dict | None, need: str | None = None, now: float | None = None) -> str:
    """What a node is doing, in one line: its state, or for a running node ``waiting (needs 1
    CPU)`` until its task starts, then its progress: ``step 120/600 (20%), 8800 rays/s, psnr
    21.34 dB, elapsed 95.2 s, eta 380.1 s`` (``live``: the node's live record; ``elapsed`` from its
    ``started`` time, else the stage's own ``wall_s``)."""
    live = live or {}
    if state != "running":
        return state
    if "started" not in live:
        return f"waiting (needs {need})" if need else "waiting"
    now = time.time() if now is None else now
    parts = []
    if "step" in live and "steps" in live:
        step, steps = int(live["step"]), int(live["steps"])
        phase = f"phase {int(live['phase'])} " if "phase" in live else ""
        parts.append(f"{phase}step {step}/{steps} ({100 * step / max(steps, 1):.0f}%)")
    elif "step" in live:
        parts.append(f"step {int(live['step'])}")
    else:
        parts.append("running")
    if "rays_per_s" in live:
        parts.append(f"{live['rays_per_s']:.0f} rays/s")
    if "psnr" in live:
        parts.append(f"psnr {live['psnr']:.2f} dB")
    parts.append(f"elapsed {_seconds(max(0.0, now - live['started']))}")
    if "eta_s" in live and "steps" in live:
        parts.append(f"eta {_seconds(live['eta_s'])}")
    return ", ".join(parts)


class Progress:
    """What the driver prints while the graph runs (``Driver.on_change``), on stderr.

    Every change of a node's activity is one plain line (``[  12.3s] [####.....] 3/16
    train_block[L0_1_1]: waiting (needs 1 CPU)``, then ``running``, ``done``). On a terminal each
    running node also has a tqdm bar, redrawn in place from its live record; elsewhere (``ray job
    submit``, CI, a log file) a running node's progress is a plain line at most every
    ``every_s`` seconds, with no control characters."""

    def __init__(self, stream=None, tty: bool | None = None, every_s: float = 30.0, clock=time.time):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.every_s, self.clock = every_s, clock
        self.seen: dict[str, str] = {}
        self.last_line: dict[str, float] = {}
        self.bars: dict = {}
        self.t0 = clock()

    def __call__(self, driver) -> None:
        runs = driver.runs
        now = self.clock()
        finished = sum(x.state.value in ("done", "cached", "failed", "cancelled") for x in runs.values())
        for name, r in runs.items():
            state, need = r.state.value, needs(r.node.resources)
            shown = "running" if state == "running" and "started" in (r.live or {}) else activity(state, r.live, need)
            if self.seen.get(name) != shown:
                self.seen[name] = shown
                extra = f" ({r.error.splitlines()[0]})" if r.error and state != "running" else ""
                self._line(f"[{now - self.t0:7.1f}s] {_bar(finished, len(runs))} {finished}/{len(runs)} "
                           f"{name}: {shown}{extra}")
            if state != "running":
                self._close(name)
                continue
            text = activity(state, r.live, need, now)
            if self.tty:
                self._draw(name, r.live or {}, text)
            elif "steps" in (r.live or {}) and now - self.last_line.get(name, -math.inf) >= self.every_s:
                self.last_line[name] = now
                self._line(f"[{now - self.t0:7.1f}s] {name}: {text}")

    def _line(self, text: str) -> None:
        if self.bars:
            from tqdm import tqdm
            tqdm.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def _draw(self, name: str, live: dict, text: str) -> None:
        from tqdm import tqdm

        bar = self.bars.get(name)
        if bar is None:
            # a terminal that reports no size (a bare pseudo-terminal) gets 120 x 40, not tqdm's
            # "-1 rows", which hides every bar
            sized = _columns(self.stream) > 0
            bar = self.bars[name] = tqdm(total=1, file=self.stream, leave=False, dynamic_ncols=sized,
                                         ncols=None if sized else 120, nrows=None if sized else 40,
                                         bar_format="|{bar:20}| {desc}")
        bar.total = max(int(live.get("steps", 1)), 1)
        bar.n = min(int(live.get("step", 0)), bar.total) if "steps" in live else 0
        bar.set_description_str(f"{name}: {text}", refresh=False)
        bar.refresh()

    def _close(self, name: str) -> None:
        bar = self.bars.pop(name, None)
        if bar is not None:
            bar.close()

    def close(self) -> None:
        for name in list(self.bars):
            self._close(name)


def live_view(rec: dict, live: dict[str, dict] | None = None, now: float | None = None) -> str:
    """A run in progress as ``status`` shows it, from its run record ``rec`` and the store's live
    records (``Store.live``; fresher than the copy the driver keeps in ``rec``): a line of node
    counts, then one line per running node (:func:`activity`), the same words as the driver's view.

    >>> print(live_view({"run_id": "r", "state": "running", "nodes": {"train_block[L0_0_0]": {
    ...     "state": "running", "needs": "1 CPU"}, "ingest": {"state": "done"}}}))
    r: running; 1 done, 1 running
      train_block[L0_0_0]: waiting (needs 1 CPU)"""
    nodes = rec.get("nodes", {})
    counts: dict[str, int] = {}
    for n in nodes.values():
        counts[n.get("state", "?")] = counts.get(n.get("state", "?"), 0) + 1
    lines = [f"{rec.get('run_id')}: {rec.get('state', '?')}; "
             + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))]
    for name, n in sorted(nodes.items()):
        if n.get("state") == "running":
            values = {**(n.get("live") or {}), **((live or {}).get(name) or {})}
            lines.append(f"  {name}: {activity('running', values, n.get('needs'), now)}")
    return "\n".join(lines)


def _columns(stream) -> int:
    """The width of the terminal ``stream`` writes to (0: unknown)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return 0


def _bar(done: int, total: int, width: int = 20) -> str:
    filled = int(width * done / max(total, 1))
    return "[" + "#" * filled + "." * (width - filled) + "]"


HEADLINE = ("psnr", "ssim", "lpips", "baked_psnr", "steps", "workers", "worker_peak_rss_gb", "n_blocks", "n_images",
            "n_cameras")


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
    trains = [r for r in runs.values() if r.node.stage == "train_block"]
    blocks = ""
    if trains:  # what a visit back retrained (docs/design.md §2.7)
        done = [r for r in trains if r.state.value == "done"]
        warm = sum("warm" in r.node.pinned for r in done)
        blocks = (f"\ntrain_block: {len(done)} computed ({warm} warm-started), "
                  f"{sum(r.state.value == 'cached' for r in trains)} cached")
    return (f"{table}\n{len(runs)} nodes: {computed} computed, {cached} cached, {failed} failed; "
            f"wall {wall_s:.1f}s{blocks}")


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)
