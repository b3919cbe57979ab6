"""Reference values the measures are read against, each with its source.

Normal active range of motion, degrees, (extension, flexion) with hyperextension negative:
the American Academy of Orthopaedic Surgeons' values (AAOS, "Joint Motion: Method of
Measuring and Recording", 1965; tabulated again in Greene & Heckman, "The Clinical
Measurement of Joint Motion", AAOS 1994). AAOS gives none for finger MCP abduction or thumb
opposition (opposition is scored on the Kapandji scale instead); those are None.

Total active motion (TAM): the American Society for Surgery of the Hand's Clinical Assessment
Committee (1976) grades a finger's TAM (MCP + PIP + DIP flexion less extension deficits)
against the normal 260 degrees: excellent at normal, good at 75 % of it or more, fair at
50 % or more, poor below 50 %.
"""

from __future__ import annotations

ROM_SOURCE = ("AAOS, Joint Motion: Method of Measuring and Recording (1965); Greene & Heckman, "
              "The Clinical Measurement of Joint Motion (AAOS, 1994)")
TAM_SOURCE = "ASSH Clinical Assessment Committee (1976): TAM against the normal 260 degrees"
TAM_NORMAL_DEG = 260.0
# (lowest share of the normal, grade), best first.
TAM_BANDS: tuple[tuple[float, str], ...] = (
    (1.0, "excellent"), (0.75, "good"), (0.5, "fair"), (0.0, "poor"))

_FINGER = {"mcp_flexion": (-45.0, 90.0), "pip_flexion": (0.0, 100.0), "dip_flexion": (-10.0, 90.0)}
NORMAL_ROM: dict[str, tuple[float, float] | None] = {
    "thumb_cmc_flexion": (-20.0, 15.0),
    "thumb_cmc_abduction": (0.0, 70.0),
    "thumb_cmc_opposition": None,
    "thumb_mcp_flexion": (0.0, 50.0),
    "thumb_mcp_abduction": None,
    "thumb_ip_flexion": (-20.0, 80.0),
    **{f"{f}_{k}": v for f in ("index", "middle", "ring", "little") for k, v in _FINGER.items()},
    **{f"{f}_mcp_abduction": None for f in ("index", "middle", "ring", "little")},
}


def tam_grade(tam_deg: float) -> str:
    """The ASSH grade of one finger's TAM in degrees."""
    share = tam_deg / TAM_NORMAL_DEG
    return next(grade for low, grade in TAM_BANDS if share >= low)
