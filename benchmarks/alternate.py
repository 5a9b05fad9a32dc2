"""Two or more trees measured alternately, each run in a fresh process of one worker script.

On a shared machine one run of each tree is not a comparison: other jobs come and go. The
micro-benchmarks that compare checkouts (``bench_forecast_path.py``, ``bench_ingest_vessels.py``)
run their own script again with ``--worker TREE`` (and their worker arguments) once per tree per
round, the trees alternating, in the tree's folder, and read the JSON the worker prints last.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


def alternate(
    script: Path,
    trees: Sequence[Path],
    rounds: int,
    worker_args: Sequence[str] = (),
    *,
    env: Mapping[str, str] | None = None,
    on_run: Callable[[int, dict[str, Any]], None] | None = None,
) -> list[list[dict[str, Any]]]:
    """Per tree, in order, the results of its ``rounds`` runs (``on_run(tree index, result)``
    after each); a worker that fails ends the program with the tail of its stderr."""
    runs: list[list[dict[str, Any]]] = [[] for _ in trees]
    for _ in range(rounds):
        for i, tree in enumerate(trees):
            cmd = [sys.executable, str(script), "--worker", str(tree), *worker_args]
            done = subprocess.run(
                cmd, env=env, cwd=tree, capture_output=True, text=True, check=False
            )
            if done.returncode != 0:
                raise SystemExit(done.stderr[-3000:])
            runs[i].append(json.loads(done.stdout.strip().splitlines()[-1]))
            if on_run is not None:
                on_run(i, runs[i][-1])
    return runs
