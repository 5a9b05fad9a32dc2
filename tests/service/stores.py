"""Helpers shared by the store and API tests: a real Redis store under a private key prefix."""

from __future__ import annotations

import uuid
from collections.abc import AsyncIterator

import redis.asyncio as aioredis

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
