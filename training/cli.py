"""Offline subcommands of ``vts``: prepare, train, evaluate, export.

Each subcommand lives in its own module under ``training.commands`` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when their
subcommand runs, so ``vts prepare`` does not pay for importing PyTorch.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence

COMMANDS = {
    "prepare": "build the training dataset from raw AIS (tracktable, NOAA CSV, generic CSV, NMEA)",
    "train": "train the supervised CNN and CNN-PPO on a prepared dataset",
    "evaluate": "score CNN-PPO and every baseline; write reports/evaluation.{md,json}",
    "export": "export the trained actor to ONNX with its JSON sidecar",
}


def main(argv: Sequence[str]) -> int:
    """Run one offline subcommand; ``argv[0]`` is its name."""
    name, rest = argv[0], list(argv[1:])
    module = importlib.import_module(f"training.commands.{name}")
    parser = argparse.ArgumentParser(prog=f"vts {name}", description=COMMANDS[name])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(module.run(args))
