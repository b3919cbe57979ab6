"""Clinical measurements of a recorded hand: joint angles in the clinical convention with
their confidence, range of motion, total active motion, opposition, span, size, tremor and
finger tapping (docs/measures.md). Pure functions over arrays; `measure_recording` is the
entry point."""

from vrmi.measure.angles import ANGLE_NAMES, ANGLES
from vrmi.measure.recording import Detected, Measured, measure_recording

__all__ = ["ANGLES", "ANGLE_NAMES", "Detected", "Measured", "measure_recording"]
