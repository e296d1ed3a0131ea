"""The compose file and the Dockerfile describe what the README promises: Redis plus several
API replicas with RELOC_STORE=redis behind a load balancer, health checks, a non-root user.
(No Docker daemon is needed: the files are checked as data.)"""
from __future__ import annotations

import re

import yaml

from service.settings import REPO_ROOT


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


def test_dockerfile_runs_as_non_root_without_torch():
    text = (REPO_ROOT / "Dockerfile").read_text()
    users = re.findall(r"^USER\s+(\S+)", text, flags=re.M)
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert "HEALTHCHECK" in text and "train]" not in text and not re.search(r"pip install[^\n]*torch", text)
    assert re.search(r'^CMD \["reloc", "serve"\]', text, flags=re.M)
