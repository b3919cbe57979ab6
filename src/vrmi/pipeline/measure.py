"""The measure job: a session -> measures.json, angles.csv and report.pdf (docs/measures.md).

Every file is built in memory first and then written whole (vrmi.files.write_atomic); a
session that cannot be measured (not a session, meshes only, damaged, a newer format, no
tracked frame) raises VrmiError before anything is written.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vrmi.errors import VrmiError
from vrmi.files import write_atomic
from vrmi.hand import HandShape, load_hand_model
from vrmi.measure import ANGLE_NAMES, Detected, Measured, measure_recording
from vrmi.recording import open_session
from vrmi.records import SessionHeader

FORMAT = "vrmi.measures/1"
OUTPUTS = ("measures.json", "angles.csv", "report.pdf")


@dataclass(frozen=True)
class SessionMeasures:
    """One session measured: where it came from, its header and the measures."""

    path: Path
    header: SessionHeader
    measured: Measured
    angles_source: str  # "session": its /vrmi/angles channel; "computed": from its poses


def measure_session(path: str | Path, mano_path: str | None = None) -> SessionMeasures:
    """Read a session and measure it; VrmiError (one line) when it cannot be measured."""
    session = open_session(path)
    header = session.hand_header()
    if not session.tracked.any():
        raise VrmiError(f"{path}: no tracked frame to measure")
    if header.hand_model == "mano" and mano_path is None:
        raise VrmiError(f"{path}: fitted with the MANO hand: give its pickle with --mano")
    model = load_hand_model(header.side, mano_path)
    if model.num_joints != len(header.joint_names):
        raise VrmiError(f"{path}: {len(header.joint_names)} joints, the {header.hand_model} hand "
                        f"model has {model.num_joints}")
    frames = session.frames
    stored = session.angles
    # Sessions before 1.2 (or of other angles than these) have none: they are computed.
    use = stored is not None and stored.names == ANGLE_NAMES and bool(stored.stored[session.tracked].all())
    measured = measure_recording(
        model, HandShape(header.betas, header.scale), header.scale_source, header.intrinsics.source,
        session.quats, session.translations, np.array([f.confidence for f in frames]),
        session.times, np.array([f.index for f in frames]),
        (stored.degrees, stored.confidence) if use and stored is not None else None,
        Detected(session.keypoints2d, header.intrinsics.fx, header.intrinsics.fy))
    return SessionMeasures(Path(path), header, measured, "session" if use else "computed")


def _rom_change(now: dict, before: dict) -> dict:
    if now.get("status") != "ok" or before.get("status") != "ok":
        return {"status": "not compared", "reason": "no range in one of the sessions"}
    change = {f"{k}_change_deg": now[k] - before[k] for k in ("min_deg", "max_deg", "arc_deg")}
    return {"status": "ok", **change,
            "low_confidence": now["low_confidence"] or before["low_confidence"]}


def compare(now: SessionMeasures, earlier: SessionMeasures) -> dict:
    """The change since an earlier session of the same hand; "not compared" with the reason
    for another hand side or when no measure is in both."""
    if now.header.side != earlier.header.side:
        return {"status": "not compared", "earlier": str(earlier.path),
                "reason": f"the earlier session is of the {earlier.header.side} hand, this one of "
                          f"the {now.header.side}: no change over time can be read"}
    a, b = now.measured.measures, earlier.measured.measures
    rom = {k: _rom_change(a["rom"][k], b["rom"][k]) for k in ANGLE_NAMES}
    tam = {f: {"status": "ok", "tam_change_deg": a["tam"][f]["tam_deg"] - b["tam"][f]["tam_deg"],
               "grade_before": b["tam"][f].get("grade"), "grade_now": a["tam"][f].get("grade")}
           if a["tam"][f]["status"] == b["tam"][f]["status"] == "ok"
           else {"status": "not compared", "reason": "no TAM in one of the sessions"} for f in a["tam"]}
    if not any(r["status"] == "ok" for r in rom.values()):
        return {"status": "not compared", "earlier": str(earlier.path),
                "reason": "no joint has a range in both sessions"}
    return {"status": "ok", "earlier": str(earlier.path), "rom": rom, "tam": tam}


def measures_document(m: SessionMeasures, comparison: dict | None) -> dict:
    """measures.json's content (docs/measures.md)."""
    h = m.header
    return {"format": FORMAT, "session": str(m.path), "side": h.side, "hand_model": h.hand_model,
            "scale_source": h.scale_source, "intrinsics_source": h.intrinsics.source,
            "angles_source": m.angles_source,
            "source_fps": h.source_fps, "duration_s": float(m.measured.times[-1] - m.measured.times[0]),
            **m.measured.measures, "comparison": comparison}


def angles_csv(measured: Measured) -> bytes:
    """One row per frame: frame, time_s, tracked, then each angle in degrees and its
    confidence (empty where the frame was lost)."""
    out = io.StringIO()
    out.write(",".join(["frame", "time_s", "tracked"] + [f"{n}_{c}" for n in ANGLE_NAMES
                                                         for c in ("deg", "confidence")]) + "\n")
    for i in range(len(measured.times)):
        ok = bool(np.isfinite(measured.angles[i]).all())
        cells = [str(int(measured.frames[i])), f"{measured.times[i]:.4f}", str(int(ok))]
        for k in range(len(ANGLE_NAMES)):
            cells += [f"{measured.angles[i, k]:.2f}" if ok else "", f"{measured.confidence[i, k]:.3f}"]
        out.write(",".join(cells) + "\n")
    return out.getvalue().encode()


def run_measure(session: str | Path, output: str | Path, earlier: str | Path | None = None,
                mano_path: str | None = None) -> dict:
    """Measure a session (and compare with an earlier one) into output/; measures.json's content."""
    from vrmi.pipeline.measure_report import report_pdf

    now = measure_session(session, mano_path)
    comparison = compare(now, measure_session(earlier, mano_path)) if earlier else None
    doc = measures_document(now, comparison)
    files = {"measures.json": (json.dumps(doc, indent=1) + "\n").encode(),
             "angles.csv": angles_csv(now.measured), "report.pdf": report_pdf(doc, now.measured)}
    out = Path(output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise VrmiError(f"cannot write {out}: {e.strerror or e}") from e
    written: list[Path] = []
    try:
        for name in OUTPUTS:
            write_atomic(out / name, files[name])
            written.append(out / name)
    except BaseException:
        for p in written:  # all three or none
            p.unlink(missing_ok=True)
        raise
    return doc
