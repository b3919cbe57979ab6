"""The texture fusion's settings, shared by the key-frame chooser and both fusers."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FusionOptions:
    size: int = 1024  # texture resolution (T x T)
    min_gap_s: float = 0.1  # at most 10 key frames per second
    max_gap_s: float = 1.0  # at least one key frame per second while the hand is tracked
    min_turn_deg: float = 7.0  # a new key frame once the hand turned or bent this much
    min_shift_m: float = 0.02  # ... or moved this far
    blur_ratio: float = 0.45  # reject frames less sharp than this share of the recent median
    edge_px: float = 6.0  # see view.py
    slots: int = 16  # views kept per texel (see TextureState)
    agree: float = 14.0  # grey levels
    sharpen: float = 1.0
    keep_keyframes: bool = True  # keep per-key-frame partial textures (texture over time)
