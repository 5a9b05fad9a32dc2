"""``vts keys create | list | revoke`` as a subprocess, against a fresh SQLite database."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from service.auth import TOKEN_RE, hash_token
from service.db import repository as repo
from service.db.migrate import open_database


def _vts(*args: str, url: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "VTS_DATABASE_URL": url}
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "keys", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )


def test_create_list_revoke(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'var' / 'vts.sqlite3'}"
    created = _vts("create", "--name", "east console", "--scope", "read", url=url)
    assert created.returncode == 0, created.stderr
    token = created.stdout.strip()
    match = TOKEN_RE.match(token)
    assert match, token
    key_id = match.group(1)
    assert key_id in created.stderr and token not in created.stderr

    listed = _vts("list", "--json", url=url)
    assert listed.returncode == 0, listed.stderr
    (row,) = json.loads(listed.stdout)
    assert row["key_id"] == key_id and row["scopes"] == "read" and row["revoked_at"] is None
    assert token not in listed.stdout

    db = open_database(url)
    with db.session() as s:
        key = repo.get_api_key(s, key_id=key_id)
        assert key is not None and key.key_sha256 == hash_token(token)
    db.dispose()

    assert _vts("revoke", key_id, url=url).returncode == 0
    assert _vts("revoke", "000000000000", url=url).returncode == 1
    (row,) = json.loads(_vts("list", "--json", url=url).stdout)
    assert row["revoked_at"] is not None

    bad = _vts("create", "--name", "x", "--scope", "admin", url=url)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
