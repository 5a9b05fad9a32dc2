"""Helpers shared by the store and API tests: a real Redis store under a private key prefix, and
a private Redis Cluster."""

from __future__ import annotations

import random
import shutil
import socket
import subprocess
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import redis.asyncio as aioredis
from redis.asyncio.cluster import RedisCluster

from service.window_store import RedisWindowStore, WindowPolicy

REDIS_URL = "redis://127.0.0.1:6379/0"


def test_prefix() -> str:
    """A key prefix no other test or deployment uses."""
    return f"vtstest-{uuid.uuid4().hex[:12]}"


test_prefix.__test__ = False  # type: ignore[attr-defined]


async def delete_prefix(url: str, prefix: str) -> None:
    """Remove every key under ``prefix`` (test clean-up)."""
    client = aioredis.Redis.from_url(url)
    try:
        keys = [k async for k in client.scan_iter(match=f"{prefix}:*", count=1000)]
        if keys:
            await client.delete(*keys)
    finally:
        await client.aclose()


async def redis_store(policy: WindowPolicy) -> AsyncIterator[RedisWindowStore]:
    """A Redis store under a fresh prefix, cleaned up afterwards."""
    prefix = test_prefix()
    store = RedisWindowStore.from_url(REDIS_URL, prefix=prefix, policy=policy)
    try:
        yield store
    finally:
        await store.aclose()
        await delete_prefix(REDIS_URL, prefix)


@contextmanager
def redis_cluster(folder: Path, nodes: int = 3) -> Iterator[str]:
    """A private Redis Cluster of ``nodes`` primaries on loopback ports (no persistence, no
    replicas), for the session; yields the URL of its first node, stops every node after."""
    server = shutil.which("redis-server")
    cli = shutil.which("redis-cli")
    assert server and cli, "the Redis Cluster tests need redis-server and redis-cli on PATH"
    ports = _cluster_ports(nodes)
    procs = []
    try:
        for port in ports:
            work = folder / str(port)
            work.mkdir(parents=True)
            argv = [server, "--port", str(port), "--bind", "127.0.0.1"]
            argv += ["--cluster-enabled", "yes", "--cluster-config-file", "nodes.conf"]
            argv += ["--save", "", "--appendonly", "no", "--logfile", "redis.log"]
            procs.append(subprocess.Popen(argv, cwd=work))
        for port in ports:
            _wait(lambda p=port: _cli(cli, p, "ping") == "PONG", f"node {port} did not start")
        create = [cli, "--cluster", "create", *(f"127.0.0.1:{p}" for p in ports)]
        created = subprocess.run(
            [*create, "--cluster-replicas", "0", "--cluster-yes"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert created.returncode == 0, created.stdout[-2000:] + created.stderr[-2000:]
        for port in ports:
            _wait(
                lambda p=port: "cluster_state:ok" in _cli(cli, p, "cluster", "info"),
                f"node {port} never saw the cluster ok",
            )
        yield f"redis://127.0.0.1:{ports[0]}"
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.wait(timeout=30)


def _cluster_ports(n: int) -> list[int]:
    """``n`` loopback ports free now whose cluster-bus ports (port + 10000) are free too (and
    below 65536, which an ephemeral port often is not)."""
    out: list[int] = []
    for port in random.sample(range(20_000, 40_000), 200):
        if all(_bindable(p) for p in (port, port + 10_000)):
            out.append(port)
            if len(out) == n:
                return out
    raise AssertionError("no free ports for a Redis Cluster")


def _bindable(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _cli(cli: str, port: int, *args: str) -> str:
    done = subprocess.run(
        [cli, "-p", str(port), *args], capture_output=True, text=True, timeout=10, check=False
    )
    return done.stdout.strip()


def _wait(ready: Callable[[], bool], message: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        assert time.monotonic() < deadline, message
        time.sleep(0.1)


async def delete_cluster_prefix(url: str, prefix: str) -> None:
    """Remove every key under ``prefix`` from every node of a Redis Cluster."""
    client = RedisCluster.from_url(url)
    try:
        keys = [k async for k in client.scan_iter(match=f"{prefix}:*", count=1000)]
        for key in keys:
            await client.delete(key)
    finally:
        await client.aclose()


async def redis_cluster_store(url: str, policy: WindowPolicy) -> AsyncIterator[RedisWindowStore]:
    """A store on the Redis Cluster at ``url`` under a fresh prefix, cleaned up afterwards."""
    prefix = test_prefix()
    store = RedisWindowStore.from_url(url, prefix=prefix, policy=policy, cluster=True)
    try:
        yield store
    finally:
        await store.aclose()
        await delete_cluster_prefix(url, prefix)
