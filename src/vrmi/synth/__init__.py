"""The embedded sample with ground truth. Entry point: ``synthesize(out_dir)``."""

from vrmi.synth.sample import synthesize

__all__ = ["synthesize"]
