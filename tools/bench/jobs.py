"""`reloc bench jobs`: localisation latency while a registration worker shares the machine.

Starts `reloc serve` with `--workers` API workers (default 2) on Redis (127.0.0.1:6379 under a
key prefix of this run, or a redis-server of our own; RELOC_STORE=redis, RELOC_JOBS=queue: the
API only queues jobs) and one `reloc worker` on the same machine with the same settings, its
niceness raised by `--worker-nice` (default 10). Both run the methods `--method`, `--methods`
and `--preset` name. The benchmark scene is registered through the API (PUT, wait=true: the
worker does it), every API worker is warmed up, then:
- phase idle: `--requests` closed-loop localisations at `--concurrency` (default 4), nothing
  else running;
- phase registering: the same load while a thread registers the same mesh under another scene
  id (`--registration-scene`) back to back through the API: PUT wait=false, the job polled to
  its end before the next PUT, so exactly one registration runs on the worker at a time (with
  methods that learn, their learn jobs run on it too). The load starts once the first
  registration is running, and lasts `--requests` localisations and until at least
  `--min-registrations` registrations have ended within it.
Reported: p50/p95/p99, requests per second and errors of both phases; the registrations that
ended within the registering phase, their mean run time (the worker's) and the share of the
phase during which one ran; and the p95 ratio registering / idle. PASS when that ratio is at most
1 + `--max-p95-rise` (the issue's target: 0.5), no request or registration failed and enough
registrations ended in the phase; the exit status is 0 only on PASS. The load generator runs on
the same machine and takes CPU from both.

Server, worker and load generator run in the session of the bench (each in a process group of
its own): where the kernel schedules sessions as groups (autogroup), niceness orders processes
within a session only, and a worker in a session of its own would get a full share of the CPU
whatever its niceness. `--separate-sessions` measures that case; in containers the same holds
per container (docker-compose.yml gives the worker a lower CPU weight instead).
"""
from __future__ import annotations

import argparse
import os
import threading
import time
from datetime import datetime

import numpy as np

from tools.bench import common


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p, vertices=60_000)
    p.add_argument("--workers", type=int, default=2, help="API worker processes (RELOC_WORKERS)")
    p.add_argument("--concurrency", type=int, default=4, help="closed-loop localisation clients")
    p.add_argument("--requests", type=int, default=120, help="timed localisations per phase (at least)")
    p.add_argument("--frames", type=int, default=20, help="distinct query frames to cycle through")
    p.add_argument("--worker-nice", type=int, default=10, help="niceness the registration worker adds (--nice)")
    p.add_argument("--max-p95-rise", type=float, default=0.5,
                   help="PASS when the registering phase's p95 is at most (1 + this) x the idle phase's")
    p.add_argument("--min-registrations", type=int, default=1,
                   help="the registering phase lasts until this many registrations ended within it")
    p.add_argument("--registration-scene", default="bench-registering",
                   help="scene id the background registrations replace, again and again")
    p.add_argument("--separate-sessions", action="store_true",
                   help="start the server and the worker each in a session of its own (where the kernel "
                        "schedules sessions as groups, autogroup, the worker's niceness then orders it against "
                        "nothing else: what separate shells or service units without CPU weights give)")
    p.add_argument("--poll", type=float, default=0.2, help="seconds between polls of a registration job")
    p.add_argument("--registration-timeout", type=float, default=600.0,
                   help="longest one registration may take (queued and running) before the run fails")
    common.add_server_arguments(p)
    common.add_method_arguments(p)


def run(args: argparse.Namespace) -> int:
    info = common.announce_machine()
    path, settings, bench, frames, uploads = common.served_bench(args)
    log = common.log_path(args, "jobs")
    worker_log = common.worker_log_path(log)
    mesh_ply, semantic_ply = common.mesh_ply_bytes(bench.mesh), common.mesh_ply_bytes(bench.mesh, semantic=True)
    env = {**common.server_env(args, args.workers, args.concurrency), "RELOC_JOBS": "queue"}
    with common.BenchRedis(args.redis_url) as redis:
        env.update(redis.env())
        own = args.separate_sessions
        with common.ServerProcess(env, log, own_session=own) as server, \
                common.WorkerProcess(server.env, args.worker_nice, worker_log, own_session=own) as worker:
            niceness, autogroup = worker.niceness(), worker.autogroup()
            sessions = "server and worker each in a session of its own" if own else \
                "server, worker and clients in one session"
            print(f"{args.workers} API workers on {server.url}, 1 registration worker at niceness +{niceness} "
                  f"({sessions}; the worker's scheduling group {autogroup or '-'}"
                  f"{'' if _autogrouping() else ', autogroup off'}), Redis {redis.url} under {redis.prefix}")
            bench_registration_s = _register_bench(args, server, worker, bench, mesh_ply, semantic_ply)
            warm_passes = common.warm(server.url, ["bench"], uploads, args.workers)
            idle = common.closed_loop(server.url, ["bench"], uploads, args.concurrency, args.requests,
                                      "phase idle", seed=1)
            registering, background = _registering_phase(args, server, worker, bench, uploads, mesh_ply,
                                                         semantic_ply)
    figures = {"machine": info, "model": os.path.basename(path), "vertices": int(len(bench.mesh.vertices)),
               "scene": bench.source, "frames": len(frames), "method": args.method,
               "methods": settings.method_names, "presets": settings.presets, "api_workers": args.workers,
               "concurrency": args.concurrency, "requests_per_phase": args.requests,
               "worker_nice": args.worker_nice, "worker_niceness_observed": niceness,
               "worker_name": worker.name, "redis_prefix": redis.prefix, "separate_sessions": own,
               "autogroup": _autogrouping(), "worker_autogroup": autogroup,
               "bench_registration_s": bench_registration_s, "warm_passes": warm_passes,
               "phases": {"idle": idle.figures(), "registering": {**registering.figures(), **background}},
               "max_p95_rise": args.max_p95_rise, "min_registrations": args.min_registrations,
               "server_log": log, "worker_log": worker_log}
    _judge(figures)
    _report(figures)
    common.write_json(args.out, figures)
    return 0 if figures["pass"] else 1


def _register_bench(args, server, worker, bench, mesh_ply: bytes, semantic_ply: bytes) -> float:
    """PUT the bench scene with wait=true (the worker registers it) and wait for its learn job,
    if the methods have one, so that the idle phase has the worker idle; the PUT's seconds."""
    code, seconds, body = server.register("bench", bench.mesh, mesh_ply, semantic_ply, model=args.model,
                                          timeout_s=args.registration_timeout)
    if code not in (200, 201):
        raise SystemExit(f"registration of the bench scene failed: {code} {body} (worker log: {worker.log_path})")
    print(f"bench scene registered by the worker in {seconds:.1f} s (PUT wait=true)")
    learning = body.get("learning")
    if learning and learning.get("status") not in ("done", "failed", "cancelled"):
        job = server.follow(learning["job_id"], args.registration_timeout, args.poll, worker.alive)
        print(f"its learn job ended {job['status']}")
    return seconds


class BackToBack(threading.Thread):
    """Registers scene_id again and again through the API, one at a time: PUT wait=false, poll
    the job until it has ended, next PUT; until `stop` is set (the running one is seen to its
    end). jobs: one dict per registration (epoch seconds: submitted, started, ended)."""

    def __init__(self, args, server, worker, bench, mesh_ply: bytes, semantic_ply: bytes) -> None:
        super().__init__(name="registrations", daemon=True)
        self.args, self.server, self.worker, self.bench = args, server, worker, bench
        self.mesh_ply, self.semantic_ply = mesh_ply, semantic_ply
        self.stop, self.running = threading.Event(), threading.Event()
        self.jobs: list[dict] = []
        self.error: str | None = None

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                self.jobs.append(self._one())
        except Exception as exc:  # the phase ends and the run fails with it
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.running.set()

    def _one(self) -> dict:
        args = self.args
        submitted = time.time()
        code, _, body = self.server.register(args.registration_scene, self.bench.mesh, self.mesh_ply,
                                             self.semantic_ply, model=args.model, wait=False)
        if code != 202:
            raise RuntimeError(f"PUT wait=false answered {code}: {body}")

        def seen(record: dict) -> None:
            if record["status"] != "queued":
                self.running.set()

        job = self.server.follow(body["job_id"], args.registration_timeout, args.poll, self.worker.alive, seen)
        now = time.time()
        started, ended = _epoch(job.get("started_at")), _epoch(job.get("ended_at")) or now
        out = {"job_id": job["job_id"], "status": job["status"], "error": job.get("error"), "submitted": submitted,
               "started": started, "ended": ended, "seen_ended": now,
               "run_s": None if started is None else ended - started, "turnaround_s": now - submitted}
        n = len(self.jobs) + 1
        run_s = "?" if out["run_s"] is None else f"{out['run_s']:.1f} s"
        print(f"registration {n} {job['status']}: ran {run_s}, {out['turnaround_s']:.1f} s from PUT to seen ended")
        return out

    def ended_within(self, t0: float) -> int:
        """Registrations that ended done at or after t0."""
        return sum(1 for j in list(self.jobs) if j["status"] == "done" and j["ended"] >= t0)


def _registering_phase(args, server, worker, bench, uploads, mesh_ply: bytes, semantic_ply: bytes):
    """The load of the idle phase while BackToBack registers; (LoadResult, registration figures)."""
    background = BackToBack(args, server, worker, bench, mesh_ply, semantic_ply)
    background.start()
    if not background.running.wait(args.registration_timeout) or background.error:
        background.stop.set()
        raise SystemExit(f"the first background registration did not start: {background.error or 'timeout'} "
                         f"(worker log: {worker.log_path})")
    t0 = time.time()
    deadline = t0 + args.registration_timeout * max(1, args.min_registrations)

    def enough() -> bool:
        return (background.ended_within(t0) >= args.min_registrations or not background.is_alive()
                or time.time() > deadline)

    res = common.closed_loop(server.url, ["bench"], uploads, args.concurrency, args.requests, "phase registering",
                             seed=2, until=enough)
    t1 = time.time()
    background.stop.set()
    background.join(args.registration_timeout)
    return res, _registration_figures(background, t0, t1)


def _registration_figures(background: BackToBack, t0: float, t1: float) -> dict:
    """What the registrations did within the phase [t0, t1] (epoch seconds)."""
    jobs = background.jobs
    within = [j for j in jobs if j["status"] == "done" and t0 <= j["ended"] <= t1]
    busy = sum(max(0.0, min(j["ended"], t1) - max(j["started"], t0)) for j in jobs if j["started"] is not None)
    runs = [j["run_s"] for j in within if j["run_s"] is not None]
    return {"registrations_completed": len(within),
            "registration_run_s_mean": float(np.mean(runs)) if runs else float("nan"),
            "registration_turnaround_s_mean": float(np.mean([j["turnaround_s"] for j in within]))
            if within else float("nan"),
            "registration_busy_fraction": busy / (t1 - t0) if t1 > t0 else float("nan"),
            "registrations_failed": sum(1 for j in jobs if j["status"] != "done"),
            "registration_error": background.error, "phase_s": t1 - t0,
            "registrations": [{**j, "submitted": j["submitted"] - t0,
                               "started": None if j["started"] is None else j["started"] - t0,
                               "ended": j["ended"] - t0, "seen_ended": j["seen_ended"] - t0} for j in jobs]}


def _judge(figures: dict) -> None:
    """Sets p95_ratio, pass and failures (why it did not pass)."""
    idle, reg = figures["phases"]["idle"], figures["phases"]["registering"]
    figures["p95_ratio"] = common.ratio(reg["latency_ms"]["p95"], idle["latency_ms"]["p95"])
    failures = []
    if not figures["p95_ratio"] <= 1.0 + figures["max_p95_rise"]:
        failures.append(f"p95 rose {figures['p95_ratio']:.2f}x (at most {1.0 + figures['max_p95_rise']:.2f}x)")
    for name, phase in figures["phases"].items():
        if phase["errors"]:
            failures.append(f"phase {name}: requests failed {phase['errors']}")
    if reg["registrations_completed"] < figures["min_registrations"]:
        failures.append(f"{reg['registrations_completed']} registration(s) ended in the registering phase "
                        f"(at least {figures['min_registrations']})")
    if reg["registrations_failed"] or reg["registration_error"]:
        failures.append(f"registrations failed: {reg['registrations_failed']} job(s) not done"
                        + (f"; {reg['registration_error']}" if reg["registration_error"] else ""))
    figures["failures"], figures["pass"] = failures, not failures


def _report(figures: dict) -> None:
    rows = []
    for name, p in figures["phases"].items():
        lat = p["latency_ms"]
        regs = [p["registrations_completed"], p["registration_run_s_mean"], p["registration_busy_fraction"]] \
            if name == "registering" else ["-", "-", "-"]
        rows.append([name, lat["n"], lat["median"], lat["p95"], lat["p99"], p["requests_per_s"],
                     sum(p["errors"].values()), *regs])
    m = figures["machine"]
    print(common.table(["phase", "requests", "p50 ms", "p95 ms", "p99 ms", "req/s", "errors", "registrations",
                        "reg run s", "reg busy"], rows,
                       title=f"localisation beside a registration worker: {figures['api_workers']} API workers, "
                             f"concurrency {figures['concurrency']}, {figures['vertices']}-vertex scene, worker "
                             f"niceness +{figures['worker_niceness_observed']}"
                             f"{' in a session of its own' if figures['separate_sessions'] else ''} "
                             f"({m['cores']} cores, {m['cpu_model']}; clients and worker on the same machine)"))
    idle, reg = figures["phases"]["idle"]["latency_ms"], figures["phases"]["registering"]["latency_ms"]
    verdict = "PASS" if figures["pass"] else "FAIL: " + "; ".join(figures["failures"])
    print(f"p95 while registering / idle: {figures['p95_ratio']:.2f}x ({reg['p95']:.0f} ms / {idle['p95']:.0f} ms; "
          f"target at most {1.0 + figures['max_p95_rise']:.2f}x): {verdict}")


def _autogrouping() -> bool | None:
    """Whether the kernel schedules sessions as groups (None where it does not say)."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as fh:
            return fh.read().strip() == "1"
    except OSError:
        return None


def _epoch(iso: str | None) -> float | None:
    """Epoch seconds of a Job record's UTC time (ISO 8601 with Z)."""
    if not iso:
        return None
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()
