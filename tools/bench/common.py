"""What the performance benchmarks share: the machine they ran on, the scene and frames they
run against, summaries, tables, JSON, and the baselines measured in the same run.

A benchmark scene is a real scene (synthetic set or the committed sample) resampled to a
requested vertex count by `scenes.resample.resample_mesh` (cached under data/cache/meshes/).
"""
from __future__ import annotations

import argparse
import io
import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scenes.dataset import Frame, SceneMesh
from scenes.resample import resample_mesh

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ("data/synth-small", "scenes/sample")


# ---------------------------------------------------------------------- machine


def reference_ms() -> float:
    """Milliseconds of a fixed pure-Python loop (the median of five): how fast the machine runs
    now. A virtual machine's core can run at different speeds from one second to the next
    (a neighbour on its sibling thread, the host's clocks), and every timing of a benchmark
    scales with it; the benchmarks print it at the start and at the end."""
    def once() -> float:
        t = time.perf_counter()
        x = 0
        for i in range(100_000):
            x += i * i
        return (time.perf_counter() - t) * 1000.0

    return float(np.median([once() for _ in range(5)]))


def machine_info() -> dict:
    """Cores this process may use, CPU model, load average, library versions, `reference_ms`."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    import onnxruntime

    return {"cores": cores, "cpu_model": model, "load_average_1_5_15": load, "python": platform.python_version(),
            "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
            "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "reference_ms": reference_ms()}


def machine_line(info: dict) -> str:
    load = info.get("load_average_1_5_15") or ["?"]
    return (f"machine: {info['cores']} cores, {info['cpu_model']}, load average {load[0]} at start "
            f"(onnxruntime {info['onnxruntime']}); reference loop {info.get('reference_ms', float('nan')):.1f} ms")


def busy_warning(info: dict) -> str | None:
    load = info.get("load_average_1_5_15") or [0.0]
    if load[0] > 0.5 * info["cores"]:
        return (f"WARNING: load average {load[0]} on {info['cores']} cores: other work shares the CPU, "
                "these timings are pessimistic; re-measure on a quiet machine")
    return None



def announce_machine() -> dict:
    """machine_info(), printed as the benchmark's first line, with a warning when the CPU is busy."""
    info = machine_info()
    print(machine_line(info))
    warn = busy_warning(info)
    if warn:
        print(warn)
    return info


# ---------------------------------------------------------------------- summaries


def summarise(values_ms: list[float] | np.ndarray) -> dict:
    """{'n', 'median', 'p95', 'p99', 'mean', 'min', 'max'} in milliseconds (NaN when empty)."""
    v = np.asarray(values_ms, dtype=np.float64)
    if len(v) == 0:
        nan = float("nan")
        return {"n": 0, "median": nan, "p95": nan, "p99": nan, "mean": nan, "min": nan, "max": nan}
    return {"n": int(len(v)), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def ratio(value: float, base: float) -> float:
    return float(value / base) if base and np.isfinite(base) and base > 0 else float("nan")


def table(headers: list[str], rows: list[list], title: str | None = None) -> str:
    """A plain fixed-width text table; floats with one decimal (ratios with two)."""
    def cell(x) -> str:
        if isinstance(x, float):
            if x != x:
                return "-"
            return f"{x:.2f}" if abs(x) < 10 else f"{x:.1f}"
        return str(x)

    cells = [[cell(x) for x in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    lines = [title] if title else []
    lines.append("  ".join(h.ljust(w) if i == 0 else h.rjust(w)
                           for i, (h, w) in enumerate(zip(headers, widths, strict=True))))
    lines.append("  ".join("-" * w for w in widths))
    for r in cells:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths, strict=False))))
    return "\n".join(lines)


def write_json(path: str | None, figures: dict) -> None:
    if not path:
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(figures, fh, indent=2, default=_json_default)
    print(f"figures written to {path}")


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# ---------------------------------------------------------------------- arguments


def add_common_arguments(p: argparse.ArgumentParser, vertices: int | None = 60_000) -> None:
    p.add_argument("--data", help=f"dataset folder (default: the first of {', '.join(DEFAULT_DATA)} that exists)")
    p.add_argument("--scene", help="scene of the dataset (default: its first scene)")
    if vertices is not None:
        p.add_argument("--vertices", type=int, default=vertices,
                       help="resample the scene mesh to about this many vertices (0 = as it is)")
    p.add_argument("--models-dir", default=str(REPO_ROOT / "models"), help="folder of installed models")
    p.add_argument("--model", help="model name (default: methods.paper.encoders.DEFAULT_MODEL)")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0 = all cores)")
    p.add_argument("--out", help="also write the figures as JSON here")


def add_method_arguments(p: argparse.ArgumentParser) -> None:
    """The deployment's methods, as the service's RELOC_METHOD, RELOC_METHODS and RELOC_PRESET
    choose them (a bench sets them from these flags only, never from the shell's variables)."""
    from methods import REGISTRY

    p.add_argument("--method", choices=tuple(REGISTRY), default="views",
                   help="the method a localisation uses (RELOC_METHOD; default 'views', the service's default)")
    p.add_argument("--methods", default="",
                   help="comma list of the methods registration prepares and workers run (RELOC_METHODS; each with "
                        "what it requires; default: --method's), e.g. 'views,paper'")
    p.add_argument("--preset", default="",
                   help="the methods' presets (RELOC_PRESET: a name for every method that has it, or "
                        "method=preset,...; default each one's default)")


def add_server_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of the `reloc serve` (and `reloc worker`) processes a bench starts."""
    p.add_argument("--ort-threads", type=int, default=0, help="RELOC_ORT_THREADS of the server (0 = cores / workers)")
    p.add_argument("--redis-url", help="Redis for the servers (default: 127.0.0.1:6379 under a key prefix of this "
                                       "run, or a redis-server of our own)")
    p.add_argument("--blas-threads", type=int, default=0,
                   help="OPENBLAS/MKL_NUM_THREADS of the server processes (0 = the server's default, 1)")
    p.add_argument("--log", help="server log file (default: a temporary file)")


def server_env(args: argparse.Namespace, workers: int, concurrency: int) -> dict[str, str]:
    """RELOC_* (and BLAS) variables of a `reloc serve` with `workers` workers for the flags of
    add_server_arguments and add_method_arguments, queueing up to `concurrency` requests."""
    env = {"RELOC_WORKERS": str(workers), "RELOC_MODELS_DIR": args.models_dir,
           "RELOC_QUEUE_SIZE": str(max(8, concurrency)), **method_env(args)}
    if args.ort_threads:
        env["RELOC_ORT_THREADS"] = str(args.ort_threads)
    if args.blas_threads:
        for name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[name] = str(args.blas_threads)
    return env


def log_path(args: argparse.Namespace, bench: str) -> str:
    """--log, else a file of this run in the temporary folder."""
    import tempfile

    return args.log or os.path.join(tempfile.gettempdir(), f"reloc-bench-{bench}-{os.getpid()}.log")


def worker_log_path(log: str) -> str:
    """The log of the `reloc worker` started beside the server that logs to `log`."""
    return os.path.splitext(log)[0] + "-worker.log"


def method_settings(args: argparse.Namespace, **fields):
    """The service Settings of the deployment the method flags describe (other fields: `fields`)."""
    from pydantic import ValidationError

    from service.settings import Settings

    try:
        return Settings(method=args.method, methods=args.methods, preset=args.preset, **fields)
    except ValidationError as exc:
        raise SystemExit(f"--method/--methods/--preset: {exc.errors()[0]['msg']}") from None


def method_env(args: argparse.Namespace) -> dict[str, str]:
    """RELOC_METHOD, RELOC_METHODS and RELOC_PRESET of a server started for the method flags."""
    return {"RELOC_METHOD": args.method, "RELOC_METHODS": args.methods, "RELOC_PRESET": args.preset}


def presets_line(settings) -> str:
    return ", ".join(f"{name}={preset}" for name, preset in settings.presets.items())


def model_dir(args: argparse.Namespace) -> str:
    from methods.base import DEFAULT_MODEL
    from methods.paper.encoders import available_models

    models = available_models(args.models_dir)
    name = args.model or DEFAULT_MODEL
    if name not in models:
        raise SystemExit(f"model {name!r} is not installed under {args.models_dir} (installed: {sorted(models)})")
    return models[name]


def threads(args: argparse.Namespace) -> int:
    if getattr(args, "threads", 0):
        return int(args.threads)
    return machine_info()["cores"]


# ---------------------------------------------------------------------- scene and frames


@dataclass
class BenchScene:
    """mesh: the (resampled) scene; frames: 640x480-like RGB-D query frames of that scene;
    source: where it came from, for the report."""

    mesh: SceneMesh
    frames: list[Frame]
    source: str


def open_bench_dataset(data: str | None):
    from scenes import open_dataset

    candidates = [data] if data else [str(REPO_ROOT / d) for d in DEFAULT_DATA]
    for path in candidates:
        if path and os.path.isdir(path):
            return open_dataset(path), path
    raise SystemExit(f"no dataset found (tried {candidates})")


def load_bench_scene(data: str | None, scene: str | None, vertices: int, max_frames: int = 60) -> BenchScene:
    """The scene's reference mesh resampled to about `vertices` and up to max_frames query
    frames of its non-training sequences (all sequences when it has no others)."""
    ds, path = open_bench_dataset(data)
    seqs = ds.sequences()
    scene = scene or seqs[0].scene
    mine = [s for s in seqs if s.scene == scene]
    if not mine:
        raise SystemExit(f"scene {scene!r} is not in {path}")
    queries = [s for s in mine if s.split != "train"] or mine
    frames: list[Frame] = []
    for seq in queries:
        for f in ds.frames(seq):
            frames.append(f)
            if len(frames) >= max_frames:
                break
        if len(frames) >= max_frames:
            break
    mesh = ds.reference_mesh(scene)
    source = f"{path}:{scene} ({len(mesh.vertices)} vertices)"
    if vertices and vertices != len(mesh.vertices):
        mesh = resample_mesh(mesh, vertices, cache_key=f"{os.path.abspath(path)}:{scene}")
    return BenchScene(mesh, frames, source)


def frame_bytes(frame: Frame, jpeg_quality: int = 90) -> tuple[bytes, bytes]:
    """(rgb JPEG bytes, depth 16-bit PNG bytes in millimetres) as reloc.client uploads them
    (`depth_png`)."""
    from PIL import Image

    from reloc.client import depth_png

    rgb = io.BytesIO()
    Image.fromarray(frame.color).save(rgb, format="JPEG", quality=jpeg_quality)
    depth_mm = np.clip(np.rint(frame.depth * 1000.0), 0, 65535).astype(np.uint16)
    return rgb.getvalue(), depth_png(depth_mm)


def bench_uploads(bench: BenchScene, count: int,
                  rgb_only: bool = False) -> tuple[list[Frame], list[tuple[bytes, bytes, dict]]]:
    """The first `count` frames and what a client uploads for each (closed_loop's uploads;
    rgb_only: no depth, b''); prints the scene line of the report."""
    frames = bench.frames[:count]
    uploads = [(*frame_bytes(f), localize_form(f)) for f in frames]
    if rgb_only:
        uploads = [(rgb, b"", {k: v for k, v in form.items() if k != "depth_scale"}) for rgb, _, form in uploads]
    sent = "JPEG alone" if rgb_only else "JPEG + 16-bit PNG"
    print(f"scene: {bench.source} -> {len(bench.mesh.vertices)} vertices; {len(frames)} frames "
          f"{frames[0].color.shape[1]}x{frames[0].color.shape[0]} ({sent}, "
          f"{np.mean([len(u[0]) + len(u[1]) for u in uploads]) / 1024:.0f} KiB per request)")
    return frames, uploads


def served_bench(args: argparse.Namespace):
    """What a bench of served methods starts from: (model folder, Settings of the method flags,
    BenchScene, frames, uploads); prints the scene and methods lines of the report."""
    path = model_dir(args)
    settings = method_settings(args)
    bench = load_bench_scene(args.data, args.scene, args.vertices, max_frames=args.frames)
    frames, uploads = bench_uploads(bench, args.frames, getattr(args, "rgb_only", False))
    print(f"methods: {', '.join(settings.method_names)}, localising with {args.method} "
          f"(presets: {presets_line(settings)})")
    return path, settings, bench, frames, uploads


def mesh_ply_bytes(mesh: SceneMesh, semantic: bool = False) -> bytes:
    """Binary PLY of the mesh with appearance (or semantic) vertex colours."""
    import trimesh

    colors = mesh.semantic_colors if semantic else mesh.colors
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=np.c_[colors, np.full(len(colors), 255, np.uint8)],
                        process=False)
    return m.export(file_type="ply")


def dynamic_classes(mesh: SceneMesh) -> list[list[int]]:
    """Distinct semantic colours of the movable vertices (the registration's dynamic_classes)."""
    if not mesh.movable.any():
        return []
    return np.unique(mesh.semantic_colors[mesh.movable], axis=0).astype(int).tolist()


# ---------------------------------------------------------------------- baselines


def encoder_baseline(bundle, netframes: list, runs: int, progress_label: str = "encoder baseline") -> dict:
    """The image encoder alone (ModelBundle.encode_image) over the prepared frames, cycling;
    one warm-up call first. Returns summarise() of the milliseconds."""
    from core.progress import Progress

    bundle.encode_image(netframes[0])
    times = []
    prog = Progress(runs, progress_label)
    for i in range(runs):
        t = time.perf_counter()
        bundle.encode_image(netframes[i % len(netframes)])
        times.append((time.perf_counter() - t) * 1000.0)
        prog.update()
    return summarise(times)


def fpfh_baseline(icp_target, frames: list[Frame], runs: int, seed: int = 0) -> dict:
    """The FPFH + RANSAC + ICP baseline of tools/eval/fpfh.py on `runs` frames: per-scene
    preparation time and summarise() of the per-frame milliseconds."""
    from core.progress import Progress
    from tools.eval.fpfh import FpfhBaseline

    base = FpfhBaseline()
    t = time.perf_counter()
    base.prepare(icp_target)
    prepare_ms = (time.perf_counter() - t) * 1000.0
    times = []
    prog = Progress(runs, "FPFH baseline")
    for i in range(runs):
        f = frames[i % len(frames)]
        t = time.perf_counter()
        base.localize(f.color, f.depth, f.intrinsics, np.random.default_rng(seed + i))
        times.append((time.perf_counter() - t) * 1000.0)
        prog.update()
    return {"prepare_ms": prepare_ms, **summarise(times)}


# ---------------------------------------------------------------------- servers


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def redis_answers(url: str) -> bool:
    import redis

    try:
        return bool(redis.Redis.from_url(url, socket_timeout=0.5, socket_connect_timeout=0.5).ping())
    except Exception:
        return False


class BenchRedis:
    """A Redis for one benchmark run: 127.0.0.1:6379 when it answers (every key under a prefix
    of this run deleted at the end, and RQ's keys of the job queues under that prefix; never a
    FLUSHALL), else a redis-server of our own on a free loopback port without persistence."""

    def __init__(self, url: str | None = None) -> None:
        import uuid

        self.prefix = f"reloc-bench-{uuid.uuid4().hex[:10]}:"
        self.url, self.proc, self._tmp = url, None, None

    def __enter__(self) -> BenchRedis:
        import shutil
        import subprocess
        import tempfile

        if self.url is None and redis_answers("redis://127.0.0.1:6379/0"):
            self.url = "redis://127.0.0.1:6379/0"
        if self.url is None:
            exe = shutil.which("redis-server")
            if exe is None:
                raise SystemExit("no Redis on 127.0.0.1:6379 and redis-server is not installed")
            port = free_port()
            self._tmp = tempfile.mkdtemp(prefix="reloc-bench-redis-")
            self.proc = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                                          "--appendonly", "no", "--dir", self._tmp],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            self.url = f"redis://127.0.0.1:{port}/0"
            deadline = time.monotonic() + 10
            while not redis_answers(self.url):
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise SystemExit("redis-server did not start")
                time.sleep(0.05)
        elif not redis_answers(self.url):
            raise SystemExit(f"Redis at {self.url} does not answer")
        return self

    def env(self) -> dict[str, str]:
        """RELOC_* variables of a server or worker on this Redis, under this run's prefix."""
        return {"RELOC_STORE": "redis", "RELOC_REDIS_URL": self.url, "RELOC_REDIS_PREFIX": self.prefix}

    def store(self):
        from service.store.redis import RedisStore

        return RedisStore(self.url, prefix=self.prefix)

    def purge_queues(self) -> int:
        """Delete RQ's keys of the job queues named under this run's prefix (the store's purge
        leaves RQ's `rq:*` keys)."""
        import redis

        from service.jobs.queue import purge_queues

        r = redis.Redis.from_url(self.url)
        try:
            return purge_queues(r, self.prefix)
        finally:
            r.close()

    def __exit__(self, *exc) -> None:
        import shutil

        try:
            if redis_answers(self.url):
                self.purge_queues()
                self.store().purge()
        finally:
            if self.proc is not None:
                self.proc.terminate()
                self.proc.wait(10)
            if self._tmp:
                shutil.rmtree(self._tmp, ignore_errors=True)


class ChildProcess:
    """A `reloc` subcommand started by a bench in its own process group, its output appended to
    log_path; stopped with SIGTERM to the group (then SIGKILL) on exit. env: the whole
    environment of the process. own_session: in a session of its own (else in the bench's).

    Where the kernel groups processes by session for scheduling (autogroup, Linux's default
    on desktops and many VMs) each session gets an equal share of a busy CPU, whatever its
    processes' niceness: nice orders processes within one session only."""

    def __init__(self, env: dict[str, str], log_path: str | None = None, own_session: bool = True) -> None:
        self.env, self.log_path, self.proc = env, log_path, None
        self.own_session = own_session
        self._log = None

    def start(self, *argv: str) -> None:
        import subprocess
        import sys

        self._log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        group = {"start_new_session": True} if self.own_session else {"process_group": 0}
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", *argv], cwd=str(REPO_ROOT), env=self.env,
                                     stdout=self._log, stderr=self._log, **group)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __exit__(self, *exc) -> None:
        import signal

        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(30)
            except Exception:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(10)
        if self._log not in (None,) and hasattr(self._log, "close"):
            self._log.close()


class ServerProcess(ChildProcess):
    """`reloc serve` on a free loopback port, ready when /readyz answers 200. env: RELOC_*
    overrides of this process's environment."""

    def __init__(self, env: dict[str, str], log_path: str | None = None, ready_timeout_s: float = 180.0,
                 own_session: bool = True) -> None:
        import secrets

        self.port = free_port()
        self.admin_token = secrets.token_hex(8)
        super().__init__({**os.environ, "RELOC_HOST": "127.0.0.1", "RELOC_PORT": str(self.port),
                          "RELOC_ADMIN_TOKEN": self.admin_token, "RELOC_SAMPLE_SCENE": "false",
                          "RELOC_LOG_LEVEL": "WARNING", **env}, log_path, own_session)
        self.ready_timeout_s = ready_timeout_s

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> ServerProcess:
        import httpx

        self.start("serve")
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"reloc serve exited with {self.proc.returncode} (log: {self.log_path})")
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"reloc serve not ready after {self.ready_timeout_s:.0f} s")
            time.sleep(0.25)

    def register(self, scene_id: str, mesh: SceneMesh, mesh_ply: bytes | None = None,
                 semantic_ply: bytes | None = None, timeout_s: float = 300.0,
                 model: str | None = None, wait: bool = True) -> tuple[int, float, dict]:
        """PUT /admin/scenes/{scene_id} (model: the installed model to register with, default the
        server's; wait=False: answered 202 with the job at once): (status code, seconds, JSON body)."""
        import httpx

        files = {"mesh": ("mesh.ply", mesh_ply or mesh_ply_bytes(mesh), "application/octet-stream"),
                 "semantic_mesh": ("semantic.ply", semantic_ply or mesh_ply_bytes(mesh, semantic=True),
                                   "application/octet-stream")}
        data = {"dynamic_classes": json.dumps(dynamic_classes(mesh)), "up": json.dumps(np.asarray(mesh.up).tolist())}
        if model:
            data["model"] = model
        if not wait:
            data["wait"] = "false"
        t = time.perf_counter()
        r = httpx.put(f"{self.url}/admin/scenes/{scene_id}", files=files, data=data,
                      headers={"Authorization": f"Bearer {self.admin_token}"}, timeout=timeout_s)
        return r.status_code, time.perf_counter() - t, r.json()

    def wait_for_method(self, scene_id: str, method: str, timeout_s: float = 900.0) -> float:
        """Seconds until GET /scenes/{scene_id} lists `method` (a learn job lands); RuntimeError
        past timeout_s."""
        import httpx

        t = time.perf_counter()
        while True:
            r = httpx.get(f"{self.url}/scenes/{scene_id}", timeout=30.0)
            if r.status_code == 200 and method in r.json().get("methods", []):
                return time.perf_counter() - t
            if time.perf_counter() - t > timeout_s:
                raise RuntimeError(f"scene {scene_id!r} has no {method!r} after {timeout_s:.0f} s: {r.text[:300]}")
            time.sleep(1.0)

    def job(self, job_id: str) -> dict:
        """GET /admin/jobs/{job_id}; RuntimeError unless it answers 200."""
        import httpx

        r = httpx.get(f"{self.url}/admin/jobs/{job_id}", headers={"Authorization": f"Bearer {self.admin_token}"},
                      timeout=30.0)
        if r.status_code != 200:
            raise RuntimeError(f"GET /admin/jobs/{job_id} answered {r.status_code}: {r.text[:300]}")
        return r.json()

    def follow(self, job_id: str, timeout_s: float = 600.0, poll_s: float = 0.2, alive=None,
               on_record=None) -> dict:
        """Poll the job until it has ended (done, failed, cancelled); its last record.
        RuntimeError after timeout_s, or when alive() (the process that runs it) turns False.
        on_record(record) sees every record read."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_record is not None:
                on_record(job)
            if job["status"] in ("done", "failed", "cancelled"):
                return job
            if alive is not None and not alive():
                raise RuntimeError(f"job {job_id} is {job['status']} and the process that runs it has exited")
            if time.monotonic() > deadline:
                raise RuntimeError(f"job {job_id} still {job['status']} after {timeout_s:.0f} s")
            time.sleep(poll_s)


class WorkerProcess(ChildProcess):
    """`reloc worker` with `nice` added to its niceness, ready when it has announced itself in
    the Redis of env's RELOC_REDIS_URL. env: the whole environment (a ServerProcess's env)."""

    def __init__(self, env: dict[str, str], nice: int = 10, log_path: str | None = None,
                 ready_timeout_s: float = 180.0, own_session: bool = True) -> None:
        import uuid

        super().__init__(env, log_path, own_session)
        self.nice, self.ready_timeout_s = nice, ready_timeout_s
        self.name = f"reloc-bench-{os.getpid()}-{uuid.uuid4().hex[:6]}"

    def __enter__(self) -> WorkerProcess:
        import redis
        from rq import Worker

        self.start("worker", "--nice", str(self.nice), "--name", self.name)
        r = redis.Redis.from_url(self.env["RELOC_REDIS_URL"])
        deadline = time.monotonic() + self.ready_timeout_s
        try:
            while not r.exists(Worker.redis_worker_namespace_prefix + self.name):
                if self.proc.poll() is not None:
                    raise RuntimeError(f"reloc worker exited with {self.proc.returncode} (log: {self.log_path})")
                if time.monotonic() > deadline:
                    self.__exit__()
                    raise RuntimeError(f"reloc worker not listening after {self.ready_timeout_s:.0f} s "
                                       f"(log: {self.log_path})")
                time.sleep(0.25)
        finally:
            r.close()
        return self

    def __exit__(self, *exc) -> None:
        import redis
        from rq import Worker

        super().__exit__(*exc)
        # RQ leaves a stopped worker's record for 60 s; this run's is of no use after it
        try:
            r = redis.Redis.from_url(self.env["RELOC_REDIS_URL"], socket_timeout=2.0)
            r.delete(Worker.redis_worker_namespace_prefix + self.name)
            r.close()
        except redis.RedisError:
            pass

    def autogroup(self) -> str | None:
        """The worker's scheduling group as /proc shows it ('/autogroup-N nice K'), if any."""
        try:
            with open(f"/proc/{self.proc.pid}/autogroup") as fh:
                return fh.read().strip()
        except OSError:
            return None

    def niceness(self) -> int | None:
        """The worker's niceness above this process's, as the OS reports it."""
        try:
            return os.getpriority(os.PRIO_PROCESS, self.proc.pid) - os.getpriority(os.PRIO_PROCESS, 0)
        except (OSError, AttributeError):
            return None


def localize_form(frame: Frame) -> dict[str, str]:
    i = frame.intrinsics
    return {"fx": repr(i.fx), "fy": repr(i.fy), "cx": repr(i.cx), "cy": repr(i.cy), "depth_scale": "1000"}


@dataclass
class LoadResult:
    """latencies_ms of the successful requests; errors: failed requests by cause; wall_s."""

    latencies_ms: list[float]
    server_total_ms: list[float]
    server_timing: list[dict]
    errors: dict[str, int]
    statuses: dict[str, int]
    wall_s: float

    @property
    def requests_per_s(self) -> float:
        return len(self.latencies_ms) / self.wall_s if self.wall_s > 0 else float("nan")

    def figures(self) -> dict:
        """Latency and server-total summaries, requests per second, errors, statuses, wall time."""
        return {"latency_ms": summarise(self.latencies_ms), "server_total_ms": summarise(self.server_total_ms),
                "requests_per_s": self.requests_per_s, "errors": self.errors, "statuses": self.statuses,
                "wall_s": self.wall_s}


def closed_loop(url: str, scene_ids: list[str], uploads: list[tuple[bytes, bytes, dict]], concurrency: int,
                requests: int, progress_label: str | None = None, seed: int = 0,
                pick: str = "random", until=None) -> LoadResult:
    """`concurrency` clients, each sending its next localisation as soon as the last answered,
    until `requests` have been sent (and, given until, past that while until() is False).
    pick: 'random' scene per request, or 'cycle' in order."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    import httpx

    from core.progress import Progress

    lock = threading.Lock()
    counter = {"next": 0, "answered": 0}
    lat, server, timings, errors, statuses = [], [], [], {}, {}
    prog = Progress(requests, progress_label) if progress_label else None
    rng = np.random.default_rng(seed)
    order = [(scene_ids[i % len(scene_ids)] if pick == "cycle" else scene_ids[int(rng.integers(len(scene_ids)))],
              uploads[int(rng.integers(len(uploads)))]) for i in range(max(requests, 1))]

    def client() -> None:
        with httpx.Client(base_url=url, timeout=120.0) as c:
            while True:
                with lock:
                    i = counter["next"]
                    counter["next"] += 1
                if i >= requests and (until is None or until()):
                    return
                scene_id, (rgb, depth, form) = order[i % len(order)]
                t = time.perf_counter()
                try:
                    files = {"rgb": ("rgb.jpg", rgb, "image/jpeg")}
                    if depth:
                        files["depth"] = ("depth.png", depth, "image/png")
                    r = c.post(f"/scenes/{scene_id}/localize", data=form, files=files)
                    ms = (time.perf_counter() - t) * 1000.0
                    body = r.json() if r.status_code == 200 else None
                    cause = None if r.status_code == 200 else f"http_{r.status_code}"
                except httpx.HTTPError as exc:
                    ms, body, cause = 0.0, None, type(exc).__name__
                with lock:
                    if cause is None:
                        lat.append(ms)
                        server.append(float(body["timing_ms"].get("total", float("nan"))))
                        timings.append(body["timing_ms"])
                        statuses[body["status"]] = statuses.get(body["status"], 0) + 1
                    else:
                        errors[cause] = errors.get(cause, 0) + 1
                    counter["answered"] += 1
                    if prog is not None and counter["answered"] <= requests:
                        prog.update()

    t0 = time.perf_counter()
    with ThreadPoolExecutor(concurrency) as pool:
        for f in [pool.submit(client) for _ in range(concurrency)]:
            f.result()
    return LoadResult(lat, server, timings, errors, statuses, time.perf_counter() - t0)


# A scene lookup that finds the loaded scene in the worker's cache takes well under a
# millisecond; one that reads it from Redis and loads it takes tens of milliseconds or more.
HIT_MS = 10.0


def missed(timing: dict) -> bool:
    """Whether the request's scene lookup (its server timing) was a cache miss."""
    return not float(timing.get("scene", np.nan)) < HIT_MS


def warm(url: str, hot: list[str], uploads: list, workers: int, most: int = 30) -> int:
    """Localise in the hot scenes until every worker holds them all; returns the passes run.

    A client keeps its connection, and the kernel hands each new connection to a worker as it
    likes, so one pass may leave a worker that never saw some scene, and a timed run would
    then measure its misses. A pass is 2 new clients cycling over the hot scenes; warm means 3
    passes per worker in a row without a miss."""
    clean, passes = 0, 0
    while clean < 3 * workers and passes < most:
        res = closed_loop(url, hot, uploads, 2, 2 * len(hot), pick="cycle")
        passes += 1
        clean = clean + 1 if not any(map(missed, res.server_timing)) and not res.errors else 0
    if clean < 3 * workers:
        print(f"WARNING: the workers still missed hot scenes after {passes} warming passes")
    return passes
