"""The ``vts`` command line.

``serve``, ``keys``, ``feed`` and ``verify`` belong to the service and need no PyTorch.
``prepare``, ``train``, ``evaluate`` and ``export`` are the offline half: they are handed to
``training.cli`` (imported only when one of them is asked for, so the service runtime never
loads training code).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from service import feed, keys_cli, verify_worker

TRAINING_COMMANDS = ("prepare", "train", "evaluate", "export")


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.config import get_settings

    settings = get_settings()
    workers = settings.workers if args.workers is None else args.workers
    if workers < 1:
        print(f"vts serve: --workers must be at least 1, got {workers}", file=sys.stderr)
        return 2
    from service.resources import redis_url_problem

    problem = redis_url_problem(settings)
    if problem is not None:
        print(f"vts serve: {problem}", file=sys.stderr)
        return 2
    if workers > 1 and not settings.redis_url:
        print(
            f"vts serve: {workers} workers need a shared window store, but VTS_REDIS_URL is not "
            "set: the in-process store lives inside one process, so each worker would hold "
            "different windows and forecasts. Set VTS_REDIS_URL (e.g. redis://127.0.0.1:6379/0) "
            "or serve with --workers 1.",
            file=sys.stderr,
        )
        return 2
    if workers > 1:
        # Migrate once here: N workers starting together would each run the migrations.
        from service.db.migrate import open_database
        from service.errors import DatabaseUnavailableError, SchemaError

        try:
            open_database(settings.database_url).dispose()
        except (DatabaseUnavailableError, SchemaError) as exc:
            print(f"vts serve: {exc}", file=sys.stderr)
            return 2
    if workers > 1:
        _share_metrics_between_workers()
    uvicorn.run(
        "service.app:create_app",
        factory=True,
        host=args.host,
        port=args.port,
        workers=workers,
        log_config=None,
        access_log=False,
    )
    return 0


def _share_metrics_between_workers() -> None:
    """Point prometheus_client's multi-process mode at an empty folder before the workers start,
    so that ``/metrics`` on any worker sums them all (:mod:`service.metrics`). An operator's own
    ``PROMETHEUS_MULTIPROC_DIR`` is used (and emptied of old value files); else a fresh one."""
    import atexit
    import os
    import shutil
    import tempfile
    from pathlib import Path

    from service.metrics import MULTIPROC_ENV

    own = os.environ.get(MULTIPROC_ENV)
    folder = Path(own or tempfile.mkdtemp(prefix="vts-metrics-"))
    if not own:
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.db"):
        old.unlink()
    os.environ[MULTIPROC_ENV] = str(folder)


def build_parser() -> argparse.ArgumentParser:
    """The service half of the parser; the training commands are listed in the help."""
    parser = argparse.ArgumentParser(
        prog="vts",
        description="VTS vessel-trajectory prediction. Offline commands: "
        + ", ".join(TRAINING_COMMANDS)
        + " (see 'vts COMMAND --help').",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    serve = sub.add_parser("serve", help="run the forecast API")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes sharing Redis (default VTS_WORKERS, 1); more than 1 needs "
        "VTS_REDIS_URL",
    )
    serve.set_defaults(func=_serve)
    keys_cli.add_arguments(sub.add_parser("keys", help="manage API keys: create | list | revoke"))
    feed.add_arguments(
        sub.add_parser(
            "feed",
            help="post AIS from an NMEA stream (tcp://, udp://) or log to the API",
            description=(feed.__doc__ or "").split("\n\n")[0],
        )
    )
    verify_worker.add_arguments(
        sub.add_parser(
            "verify",
            help="live verification in a process of its own (beside API replicas run with "
            "VTS_VERIFICATION_INTERVAL_S=0)",
            description=(verify_worker.__doc__ or "").split("\n\n")[0],
        )
    )
    for name in TRAINING_COMMANDS:
        sub.add_parser(name, help=f"offline: {name} (needs the 'train' extra)", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vts`` console script."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list and args_list[0] in TRAINING_COMMANDS:
        try:
            training_cli = importlib.import_module("training.cli")
        except ImportError as exc:
            print(
                f"vts {args_list[0]}: the training extra is not installed ({exc}); "
                "install with: pip install -e '.[train]'",
                file=sys.stderr,
            )
            return 2
        return int(training_cli.main(args_list))
    args = build_parser().parse_args(args_list)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
