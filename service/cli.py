"""The ``vts`` command line.

``serve`` and ``keys`` belong to the service and need no PyTorch. ``prepare``, ``train``,
``evaluate`` and ``export`` are the offline half: they are handed to ``training.cli`` (imported
only when one of them is asked for, so the service runtime never loads training code).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from service import keys_cli

TRAINING_COMMANDS = ("prepare", "train", "evaluate", "export")


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    uvicorn.run(
        "service.app:create_app",
        factory=True,
        host=args.host,
        port=args.port,
        workers=1,
        log_config=None,
        access_log=False,
    )
    return 0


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
    serve.set_defaults(func=_serve)
    keys_cli.add_arguments(sub.add_parser("keys", help="manage API keys: create | list | revoke"))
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
