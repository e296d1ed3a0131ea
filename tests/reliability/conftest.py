"""Fixtures of the reliability suite: apps on the in-memory or a Redis store of our own, and a
tally of every bad input tried, written as JSON when `--reliability-results FILE` is given
(`python tests/reliability/results_table.py FILE` prints it as the note's table)."""
from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.reliability.helpers import TALLY, Tally, settings


@pytest.fixture(scope="session")
def tally(pytestconfig) -> Iterator[Tally]:
    yield TALLY
    target = pytestconfig.getoption("--reliability-results")
    if target:
        path = Path(target)
        old = json.loads(path.read_text()) if path.exists() else {}
        new = TALLY.as_dict()
        for section, values in new.items():
            old.setdefault(section, {}).update(values)
        path.write_text(json.dumps(old, indent=1, sort_keys=True))


# ---------------------------------------------------------------------- apps


@pytest.fixture
def make_app(fast_registration, open_client):
    """make_app(scene_store=None, models=None, **settings) -> an entered TestClient (server
    errors become 500s); models: the loaded model bundles (default none: the default method
    reads none). Registrations reuse the artifacts of an identical earlier one."""
    del fast_registration  # requested for its side effect
    from service.store.redis import RedisStore

    def make(scene_store=None, models=None, **kw):
        if isinstance(scene_store, RedisStore):
            kw.setdefault("store", "redis")
            kw.setdefault("jobs", "inline")  # these tests are of the API and the store, not of workers
        return open_client(settings(**kw), scene_store, models)

    return make


# ---------------------------------------------------------------------- Redis of our own


@pytest.fixture(scope="session")
def private_redis(tmp_path_factory):
    """A redis-server of this suite on a free loopback port (never the machine's 6379)."""
    from tests.conftest import RedisServer

    server = RedisServer(tmp_path_factory.mktemp("reliability-redis"))
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def redis_store(private_redis):
    """A RedisStore on the private server under a prefix of its own, purged afterwards."""
    import uuid

    from service.store.redis import RedisStore

    store = RedisStore(private_redis.url, prefix=f"rel-{uuid.uuid4().hex[:10]}:", timeout_s=2.0)
    yield store
    try:
        store.purge()
    except Exception:
        pass
