"""The seed ensemble's graph, members side by side or stacked: what ONNX Runtime spends on each.

    python benchmarks/bench_fused_ensemble.py [--model models/cnn_ppo_actor.onnx] [--rounds 6]
        [--out reports/fused-ensemble]

Reads the members of an exported ensemble (:func:`training.model.ensemble.load_onnx_members`),
writes them twice to a temporary folder: as :class:`training.model.ensemble.EnsembleActor` (each
member's layers, the graph ``vts export`` wrote before 2026-12-17) and as
:class:`training.model.ensemble.FusedEnsemble` (``vts export`` since: one convolution for the
members' first layers, a grouped one for their second, batched matrix products), and times one
call of each at batch 1 and 1,000 with the inputs the service builds, in the service's session
(:func:`service.predictor._session`: 1 and 2 intra-op threads, the batch session's threads not
spinning), alternating the two graphs over ``--rounds`` rounds so that a machine that speeds up
or slows down meets both. Medians over rounds, and the largest difference of the two graphs'
moves. Writes ``OUT.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.predictor import _session  # noqa: E402
from training.model.ensemble import (  # noqa: E402
    DEFAULT_COMBINE,
    EnsembleActor,
    combine_key,
    load_onnx_members,
)
from training.model.export import (  # noqa: E402
    INPUT_NAME,
    OUTPUT_NAME,
    PRIORS_INPUT_NAME,
    STATE_INPUT_NAME,
    export_gated_onnx,
    random_valid_inputs,
)

#: (batch, intra-op threads, spinning, calls per round).
CASES = ((1, 1, True, 400), (1000, 1, True, 10), (1000, 2, False, 10))


def measure(model: Path, rounds: int) -> dict[str, Any]:
    """Both graphs of ``model``'s members, timed alternately; the report's document."""
    actors, card = load_onnx_members(model)
    combine = DEFAULT_COMBINE if card.ensemble is None else combine_key(card.ensemble.combine)
    ensemble = EnsembleActor(actors, combine).eval()
    features = card.feature_config
    inputs = {b: random_valid_inputs(features, b, seed=b) for b in {c[0] for c in CASES}}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {"separate": Path(tmp) / "separate.onnx", "fused": Path(tmp) / "fused.onnx"}
        export_gated_onnx(ensemble, paths["separate"], fuse=False)
        export_gated_onnx(ensemble, paths["fused"])
        sessions = {
            (name, threads, spin): _session(path, threads, spin=spin)
            for name, path in paths.items()
            for _, threads, spin, _ in CASES
        }
        feeds = {
            b: {INPUT_NAME: m, STATE_INPUT_NAME: s, PRIORS_INPUT_NAME: p}
            for b, (m, s, p) in inputs.items()
        }
        moves = {
            name: sessions[(name, 1, True)].run([OUTPUT_NAME], feeds[1000])[0] for name in paths
        }
        times: dict[str, list[float]] = {}
        for _ in range(rounds):
            for name in paths:
                for batch, threads, spin, calls in CASES:
                    session = sessions[(name, threads, spin)]
                    for _ in range(3):
                        session.run([OUTPUT_NAME], feeds[batch])
                    start = time.perf_counter()
                    for _ in range(calls):
                        session.run([OUTPUT_NAME], feeds[batch])
                    per_call_ms = (time.perf_counter() - start) / calls * 1e3
                    times.setdefault(f"{name} {batch} {threads}", []).append(per_call_ms)
        nodes = {name: _op_counts(path) for name, path in paths.items()}
    return {
        "command": "python benchmarks/bench_fused_ensemble.py " + " ".join(sys.argv[1:]),
        "model": str(model.resolve().relative_to(REPO))
        if model.resolve().is_relative_to(REPO)
        else str(model),
        "version": card.version,
        "members": len(actors),
        "load_average_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "rounds": rounds,
        "cases": [
            {
                "batch": batch,
                "threads": threads,
                "spinning": spin,
                **{
                    name: {
                        "median_ms": float(np.median(times[f"{name} {batch} {threads}"])),
                        "min_ms": float(np.min(times[f"{name} {batch} {threads}"])),
                    }
                    for name in ("separate", "fused")
                },
            }
            for batch, threads, spin, _ in CASES
        ],
        "max_abs_move_difference_km": float(np.max(np.abs(moves["fused"] - moves["separate"]))),
        "nodes": nodes,
    }


def _op_counts(path: Path) -> dict[str, int]:
    import onnx

    counts: dict[str, int] = {}
    for node in onnx.load(str(path)).graph.node:
        counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return {"total": sum(counts.values()), **dict(sorted(counts.items()))}


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    lines = [
        "# The seed ensemble's graph: members side by side or stacked",
        "",
        f"`{doc['command']}` on {doc['model']} ({doc['version']}, {doc['members']} members); "
        f"load average {doc['load_average_1min']:.1f} on {doc['cpu_count']} shared cores at the "
        f"end; median (min) ms per ONNX call over {doc['rounds']} alternating rounds.",
        "",
        "| batch | intra-op threads | members side by side | members stacked (fused) "
        "| fused / side by side |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c in doc["cases"]:
        sep, fused = c["separate"], c["fused"]
        lines.append(
            f"| {c['batch']:,} | {c['threads']}{'' if c['spinning'] else ' (not spinning)'} | "
            f"{sep['median_ms']:.3f} ({sep['min_ms']:.3f}) | {fused['median_ms']:.3f} "
            f"({fused['min_ms']:.3f}) | {fused['median_ms'] / sep['median_ms']:.2f} |"
        )
    lines += [
        "",
        f"Largest difference of the two graphs' moves at batch 1,000: "
        f"{doc['max_abs_move_difference_km']:.2g} km. Nodes: side by side "
        f"{doc['nodes']['separate']['total']} ({doc['nodes']['separate'].get('Conv', 0)} Conv, "
        f"{doc['nodes']['separate'].get('Gemm', 0) + doc['nodes']['separate'].get('MatMul', 0)} "
        f"Gemm/MatMul), fused {doc['nodes']['fused']['total']} "
        f"({doc['nodes']['fused'].get('Conv', 0)} Conv, "
        f"{doc['nodes']['fused'].get('Gemm', 0) + doc['nodes']['fused'].get('MatMul', 0)} "
        "Gemm/MatMul).",
        "",
    ]
    path.write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "models" / "cnn_ppo_actor.onnx")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "fused-ensemble")
    args = parser.parse_args()
    doc = measure(args.model, args.rounds)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    write_markdown(doc, args.out.with_suffix(".md"))
    print(args.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
