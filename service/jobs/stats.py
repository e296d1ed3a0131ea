"""Job outcomes and durations per kind, for /metrics.

In the embedded setup they are this process's counters; with workers they are kept in Redis
(the workers count, every API replica renders the same totals), so a scrape of any replica
shows the whole deployment's jobs.
"""
from __future__ import annotations

import redis

from service.metrics import Counter, Histogram

# job durations run from a second to many minutes
DURATION_BUCKETS = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 180.0, 300.0, 600.0, 1800.0)
OUTCOMES_NAME = "reloc_jobs_total"
OUTCOMES_HELP = "jobs ended, by kind and outcome (done, failed, cancelled, retried, abandoned)"
DURATION_NAME = "reloc_job_duration_seconds"
DURATION_HELP = "run time of jobs that ended, by kind"


class LocalStats:
    """This process's job counters."""

    def __init__(self) -> None:
        self.outcomes = Counter(OUTCOMES_NAME, OUTCOMES_HELP, ("kind", "outcome"))
        self.durations = Histogram(DURATION_NAME, DURATION_HELP, ("kind",), DURATION_BUCKETS)

    def record(self, kind: str, outcome: str, duration_s: float | None) -> None:
        self.outcomes.inc(kind, outcome)
        if duration_s is not None:
            self.durations.observe(duration_s, kind)

    def lines(self) -> list[str]:
        return self.outcomes.render() + self.durations.render()


class RedisStats:
    """The deployment's job counters in one Redis hash."""

    def __init__(self, client: redis.Redis, key: str) -> None:
        self.r, self.key = client, key

    def record(self, kind: str, outcome: str, duration_s: float | None) -> None:
        pipe = self.r.pipeline(transaction=True)
        pipe.hincrby(self.key, f"n|{kind}|{outcome}", 1)
        if duration_s is not None:
            pipe.hincrbyfloat(self.key, f"sum|{kind}", float(duration_s))
            pipe.hincrby(self.key, f"count|{kind}", 1)
            for b in DURATION_BUCKETS:
                if duration_s <= b:
                    pipe.hincrby(self.key, f"le|{kind}|{b:g}", 1)
        pipe.execute()

    def lines(self) -> list[str]:
        fields = {k.decode(): v.decode() for k, v in self.r.hgetall(self.key).items()}
        outcomes = Counter(OUTCOMES_NAME, OUTCOMES_HELP, ("kind", "outcome"))
        out_lines = [f"# HELP {DURATION_NAME} {DURATION_HELP}", f"# TYPE {DURATION_NAME} histogram"]
        kinds = sorted({k.split("|")[1] for k in fields if k.startswith("count|")})
        for name, value in fields.items():
            parts = name.split("|")
            if parts[0] == "n" and len(parts) == 3:
                outcomes.inc(parts[1], parts[2], amount=float(value))
        for kind in kinds:
            for b in DURATION_BUCKETS:
                n = fields.get(f"le|{kind}|{b:g}", 0)
                out_lines.append(f'{DURATION_NAME}_bucket{{kind="{kind}",le="{b:g}"}} {n}')
            count = fields.get(f"count|{kind}", "0")
            out_lines.append(f'{DURATION_NAME}_bucket{{kind="{kind}",le="+Inf"}} {count}')
            out_lines.append(f'{DURATION_NAME}_sum{{kind="{kind}"}} {float(fields.get(f"sum|{kind}", 0)):.6f}')
            out_lines.append(f'{DURATION_NAME}_count{{kind="{kind}"}} {count}')
        return outcomes.render() + out_lines


def queue_lines(counts: dict[str, dict[str, int]]) -> list[str]:
    """Gauges of jobs waiting and running per kind."""
    out = ["# HELP reloc_job_queue_length jobs waiting for a worker, by kind", "# TYPE reloc_job_queue_length gauge"]
    out += [f'reloc_job_queue_length{{kind="{k}"}} {c["queued"]}' for k, c in sorted(counts.items())]
    out += ["# HELP reloc_jobs_running jobs a worker runs now, by kind", "# TYPE reloc_jobs_running gauge"]
    out += [f'reloc_jobs_running{{kind="{k}"}} {c["running"]}' for k, c in sorted(counts.items())]
    return out
