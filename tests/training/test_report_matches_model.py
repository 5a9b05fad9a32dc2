"""The committed evaluation report describes the committed model (same ONNX sha256)."""

from __future__ import annotations

import json
from pathlib import Path

from service.core.model_card import ModelCard, sha256_file, sidecar_path

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "models" / "cnn_ppo_actor.onnx"
REPORT_JSON = REPO / "reports" / "evaluation.json"
REPORT_MD = REPO / "reports" / "evaluation.md"


def test_committed_report_describes_the_committed_model() -> None:
    if not MODEL.is_file():
        # No shipped model: a report may exist, but it must not claim to describe one.
        if REPORT_JSON.is_file():
            doc = json.loads(REPORT_JSON.read_text())
            assert Path(doc["model"]["path"]).resolve() != MODEL.resolve(), (
                f"{REPORT_JSON} describes {MODEL}, which is not in the repository"
            )
        return
    assert REPORT_JSON.is_file() and REPORT_MD.is_file(), (
        f"{MODEL} is committed without its evaluation: run `vts evaluate --model "
        "models/cnn_ppo_actor.onnx` and commit reports/"
    )
    digest = sha256_file(MODEL)
    doc = json.loads(REPORT_JSON.read_text())
    assert doc["model"]["onnx_sha256"] == digest, (
        f"reports/evaluation.json describes a model with sha256 {doc['model']['onnx_sha256']}, "
        f"but {MODEL.name} has {digest}: re-run `vts evaluate` on the committed model"
    )
    assert Path(doc["model"]["path"]).name == MODEL.name
    assert ModelCard.load(sidecar_path(MODEL)).onnx_sha256 == digest
    assert digest in REPORT_MD.read_text(), "evaluation.md names a different model"
    figures = [REPORT_JSON.parent / f for f in doc["figures"]]
    assert figures and all(f.is_file() for f in figures), "figures of the report are missing"
