"""Errors of a fitted session against ground truth (the synthetic sample).

Entry point: ``evaluate(session, truth_dir) -> dict``.
"""

from vrmi.evaluate.metrics import evaluate, mpjpe, pa_mpjpe, procrustes_align

__all__ = ["evaluate", "mpjpe", "pa_mpjpe", "procrustes_align"]
