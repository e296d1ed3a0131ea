"""Prometheus text metrics of one worker process: requests, latencies, localisation outcomes.

Kept dependency-free and small: counters and histograms with label tuples, rendered in the
Prometheus text exposition format (version 0.0.4). Each worker reports its own numbers;
Prometheus sums them over the replicas it scrapes.
"""
from __future__ import annotations

import threading
from collections import defaultdict
from collections.abc import Callable

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.5, 5.0, 10.0, 30.0)


def _labels(names: tuple[str, ...], values: tuple[str, ...]) -> str:
    if not names:
        return ""
    esc = (v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") for v in values)
    return "{" + ",".join(f'{n}="{v}"' for n, v in zip(names, esc, strict=False)) + "}"


class Counter:
    def __init__(self, name: str, help_text: str, labels: tuple[str, ...] = ()) -> None:
        self.name, self.help, self.labels = name, help_text, labels
        self._values: dict[tuple[str, ...], float] = defaultdict(float)
        self._lock = threading.Lock()

    def inc(self, *values: str, amount: float = 1.0) -> None:
        with self._lock:
            self._values[tuple(values)] += amount

    def value(self, *values: str) -> float:
        return self._values.get(tuple(values), 0.0)

    def render(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} counter"]
        with self._lock:
            for key, v in sorted(self._values.items()):
                out.append(f"{self.name}{_labels(self.labels, key)} {v:g}")
        return out


class Histogram:
    def __init__(self, name: str, help_text: str, labels: tuple[str, ...] = (),
                 buckets: tuple[float, ...] = LATENCY_BUCKETS) -> None:
        self.name, self.help, self.labels, self.buckets = name, help_text, labels, buckets
        self._counts: dict[tuple[str, ...], list[int]] = {}
        self._sums: dict[tuple[str, ...], float] = defaultdict(float)
        self._lock = threading.Lock()

    def observe(self, value: float, *values: str) -> None:
        key = tuple(values)
        with self._lock:
            counts = self._counts.setdefault(key, [0] * (len(self.buckets) + 1))
            for i, b in enumerate(self.buckets):
                if value <= b:
                    counts[i] += 1
            counts[-1] += 1
            self._sums[key] += value

    def render(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        with self._lock:
            for key, counts in sorted(self._counts.items()):
                for b, c in zip(self.buckets, counts, strict=False):  # counts[-1] is +Inf
                    out.append(f"{self.name}_bucket{_labels(self.labels + ('le',), key + (f'{b:g}',))} {c}")
                out.append(f"{self.name}_bucket{_labels(self.labels + ('le',), key + ('+Inf',))} {counts[-1]}")
                out.append(f"{self.name}_sum{_labels(self.labels, key)} {self._sums[key]:.6f}")
                out.append(f"{self.name}_count{_labels(self.labels, key)} {counts[-1]}")
        return out


class Gauge:
    """A value read when scraped."""

    def __init__(self, name: str, help_text: str, read: Callable[[], float]) -> None:
        self.name, self.help, self.read = name, help_text, read

    def render(self) -> list[str]:
        try:
            v = float(self.read())
        except Exception:
            return []
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} gauge", f"{self.name} {v:g}"]


class Metrics:
    """The metrics of the service."""

    def __init__(self) -> None:
        self.requests = Counter("reloc_http_requests_total", "HTTP requests by method, route and status",
                                ("method", "route", "status"))
        self.latency = Histogram("reloc_http_request_duration_seconds", "HTTP request latency",
                                 ("method", "route"))
        self.outcomes = Counter("reloc_localize_outcomes_total", "localisation answers by status and reason",
                                ("status", "reason"))
        self.stages = Histogram("reloc_localize_stage_seconds", "time per localisation stage", ("stage",))
        self.rejected = Counter("reloc_localize_rejected_total", "localisations refused with 429 (queue full)")
        self.registrations = Counter("reloc_registrations_total", "scene registrations by result", ("result",))
        self.gauges: list[Gauge] = []
        # more lines rendered at each scrape (the job queue's, read from where the jobs are)
        self.sources: list[Callable[[], list[str]]] = []

    def gauge(self, name: str, help_text: str, read: Callable[[], float]) -> None:
        self.gauges.append(Gauge(name, help_text, read))

    def render(self) -> str:
        lines: list[str] = []
        for m in (self.requests, self.latency, self.outcomes, self.stages, self.rejected, self.registrations):
            lines.extend(m.render())
        for g in self.gauges:
            lines.extend(g.render())
        for source in self.sources:
            try:
                lines.extend(source())
            except Exception:  # a scrape must not fail because one source cannot answer now
                continue
        return "\n".join(lines) + "\n"
