"""``vts keys create | list | revoke``: manage the API keys in ``VTS_DATABASE_URL``.

``create`` prints the token once on stdout (nothing else goes to stdout, so it can be captured
with ``TOKEN=$(vts keys create ...)``); only its sha256 is stored. Changes reach running services
within their key-cache refresh (5 s).
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime

from service.db.models import SCOPES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``keys`` sub-commands."""
    parser.add_argument(
        "--database-url", default=None, help="override VTS_DATABASE_URL (default: the setting)"
    )
    sub = parser.add_subparsers(dest="keys_command", required=True)
    create = sub.add_parser("create", help="create a key and print its token once")
    create.add_argument("--name", required=True, help="who holds the key (a console, a feeder)")
    create.add_argument(
        "--scope",
        action="append",
        choices=SCOPES,
        required=True,
        dest="scopes",
        help="repeat for several: --scope ingest --scope read",
    )
    listing = sub.add_parser("list", help="list keys (ids, names, scopes; never tokens)")
    listing.add_argument("--json", action="store_true", help="one JSON array instead of a table")
    revoke = sub.add_parser("revoke", help="revoke a key by its id")
    revoke.add_argument("key_id")
    parser.set_defaults(func=run)


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.strftime("%Y-%m-%dT%H:%M:%SZ")


def run(args: argparse.Namespace) -> int:
    """Run one ``keys`` sub-command; returns the exit status."""
    from service.auth import generate_key
    from service.config import get_settings
    from service.db import repository
    from service.db.migrate import open_database
    from service.errors import VtsError

    try:
        database = open_database(args.database_url or get_settings().database_url)
    except VtsError as exc:
        print(f"vts keys: {exc}", file=sys.stderr)
        return 2
    now = datetime.now(UTC)
    try:
        if args.keys_command == "create":
            new = generate_key()
            with database.session() as session:
                key = repository.create_api_key(
                    session,
                    key_id=new.key_id,
                    key_sha256=new.sha256,
                    name=args.name,
                    scopes=args.scopes,
                    now=now,
                )
                scopes = key.scopes
            print(
                f"created key {new.key_id} ({args.name}, scopes {scopes}); the token below is "
                "shown once and cannot be recovered:",
                file=sys.stderr,
            )
            print(new.token)
            return 0
        if args.keys_command == "list":
            with database.session() as session:
                rows = [
                    {
                        "key_id": k.key_id,
                        "name": k.name,
                        "scopes": k.scopes,
                        "created_at": _iso(k.created_at),
                        "revoked_at": _iso(k.revoked_at),
                    }
                    for k in repository.list_api_keys(session)
                ]
            if args.json:
                print(json.dumps(rows, indent=2))
            else:
                print(f"{'key_id':<14} {'scopes':<12} {'created_at':<21} {'revoked_at':<21} name")
                for r in rows:
                    print(
                        f"{r['key_id']:<14} {r['scopes']:<12} {r['created_at']:<21} "
                        f"{r['revoked_at'] or '-':<21} {r['name']}"
                    )
            return 0
        with database.session() as session:
            found = repository.revoke_api_key(session, key_id=args.key_id, now=now)
        if not found:
            print(f"vts keys: no key {args.key_id!r}", file=sys.stderr)
            return 1
        print(f"revoked key {args.key_id}", file=sys.stderr)
        return 0
    finally:
        database.dispose()
