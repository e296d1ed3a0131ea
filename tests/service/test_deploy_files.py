"""The compose file and the Dockerfile describe what the README promises: Redis plus several
API replicas with RELOC_STORE=redis behind a load balancer, job workers on the same Redis,
health checks, a non-root user. (No Docker daemon is needed: the files are checked as data.)"""
from __future__ import annotations

import re

import yaml

from service.settings import REPO_ROOT

# SIGTERM lets a worker finish its running job: compose must wait about that long before SIGKILL
MIN_WORKER_GRACE_S = 60


def duration_s(value: str | int) -> float:
    """Seconds of a compose duration: 90, '90s', '2m', '1m30s', '1h'."""
    if isinstance(value, int | float):
        return float(value)
    parts = re.fullmatch(r"(?:(\d+)h)?(?:(\d+)m(?!s))?(?:(\d+)s)?(?:(\d+)ms)?", value.strip())
    if not parts or not any(parts.groups()):
        raise ValueError(f"not a compose duration: {value!r}")
    h, m, s, ms = (int(g or 0) for g in parts.groups())
    return h * 3600 + m * 60 + s + ms / 1000


def test_compose_scales_api_on_redis():
    doc = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    assert {"redis", "api", "lb"} <= set(services)
    api = services["api"]
    assert api["environment"]["RELOC_STORE"] == "redis"
    assert api["environment"]["RELOC_REDIS_URL"].startswith("redis://redis:")
    assert api["deploy"]["replicas"] >= 2
    for name in ("redis", "api", "lb"):
        assert "healthcheck" in services[name], name
    assert services["lb"]["depends_on"]["api"]["condition"] == "service_healthy"
    assert "api:8000" in (REPO_ROOT / "deploy" / "nginx.conf").read_text()


def test_compose_runs_job_workers_on_the_same_redis():
    services = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())["services"]
    assert "worker" in services
    worker, api = services["worker"], services["api"]
    assert worker["command"] == ["reloc", "worker"]
    assert worker["image"] == api["image"]
    env = worker["environment"]
    assert env["RELOC_STORE"] == "redis"
    assert env["RELOC_REDIS_URL"] == api["environment"]["RELOC_REDIS_URL"]
    # a registration prepares the methods the API runs: the two must name the same ones
    for name in ("RELOC_METHODS", "RELOC_PRESET", "RELOC_PLUGINS"):
        assert env.get(name) == api["environment"].get(name), name
    assert api["environment"].get("RELOC_JOBS", "auto") in ("auto", "queue")
    assert worker["depends_on"]["redis"]["condition"] == "service_healthy"
    assert worker["deploy"]["resources"]["limits"]["memory"]
    assert duration_s(worker["stop_grace_period"]) >= MIN_WORKER_GRACE_S
    # a worker serves no HTTP: the image's /readyz check must be replaced, not inherited
    check = " ".join(worker["healthcheck"]["test"])
    assert "readyz" not in check and "ping" in check
    assert worker.get("read_only") is True and "no-new-privileges:true" in worker["security_opt"]


def test_compose_duration_parser():
    assert duration_s("120s") == 120 and duration_s("2m") == 120 and duration_s("1m30s") == 90
    assert duration_s(90) == 90 and duration_s("1h") == 3600 and duration_s("500ms") == 0.5


def test_compose_header_says_how_to_scale():
    head = (REPO_ROOT / "docker-compose.yml").read_text().split("services:", 1)[0]
    assert "docker compose up --build --scale api=3 --scale worker=2" in head


def test_dockerfile_runs_as_non_root_without_torch():
    text = (REPO_ROOT / "Dockerfile").read_text()
    users = re.findall(r"^USER\s+(\S+)", text, flags=re.M)
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert "HEALTHCHECK" in text and "train]" not in text and not re.search(r"pip install[^\n]*torch", text)
    assert re.search(r'^CMD \["reloc", "serve"\]', text, flags=re.M)
    # compose's `command: ["reloc", "worker"]` replaces CMD; an ENTRYPOINT would prefix it
    assert not re.search(r"^ENTRYPOINT", text, flags=re.M)
