"""Evaluation stage: every method scored on identical samples, the judged replay, cross-region
rotations, figures and reports."""
