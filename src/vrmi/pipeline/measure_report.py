"""report.pdf: a clinician's page set for one measured session (matplotlib, no display).

1. The header, the ROM table with the normal values beside it, TAM grades.
2. Each finger's angles over time: confident values solid, low-confidence ones faint, the
   frames of the extremes marked.
3. Tremor spectra, tapping, opposition, span, composite flexion, hand size, and the hand
   (its fitted skeleton as the camera saw it) at its most flexed, most extended and widest.
4. Every caveat, and the comparison with an earlier session when there is one.
"""

from __future__ import annotations

import io
import textwrap

import numpy as np

from vrmi.hand.model import KEYPOINT_BONES
from vrmi.measure import ANGLES, Measured
from vrmi.measure.motion import LOW_CONFIDENCE

_PAGE = (8.27, 11.69)  # A4, inches
_FINGERS = ("thumb", "index", "middle", "ring", "little")


def _fmt(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:.0f}{unit}"


def _rom_rows(doc: dict) -> list[list[str]]:
    rows = []
    for s in ANGLES:
        r = doc["rom"][s.name]
        normal = r["normal_deg"]
        ref = "-" if normal is None else f"{normal[0]:.0f} to {normal[1]:.0f}"
        if r["status"] != "ok":
            rows.append([s.name.replace("_", " "), "-", "-", "-", ref, r["reason"][:28]])
            continue
        flag = "LOW CONF." if r["low_confidence"] else ""
        rows.append([s.name.replace("_", " "), _fmt(r["min_deg"]), _fmt(r["max_deg"]), _fmt(r["arc_deg"]),
                     ref, f"{r['min_frame']} / {r['max_frame']} {flag}"])
    return rows


def _page_table(pdf, plt, doc: dict) -> None:
    fig = plt.figure(figsize=_PAGE)
    fig.text(0.06, 0.965, "Hand measurements", fontsize=16, weight="bold")
    fig.text(0.06, 0.945, f"session {doc['session']}  |  {doc['side']} hand  |  "
             f"{doc['frames']['tracked']}/{doc['frames']['total']} frames tracked  |  "
             f"{doc['duration_s']:.1f} s", fontsize=8)
    fig.text(0.06, 0.93, "Patient and visit: as filed with this recording in the clinic's records.",
             fontsize=8)
    ax = fig.add_axes((0.04, 0.36, 0.92, 0.55))
    ax.axis("off")
    table = ax.table(cellText=_rom_rows(doc), colLabels=["joint, motion", "min °", "max °", "arc °",
                                                          "normal °", "frames min / max"],
                     loc="upper center", colWidths=[0.3, 0.09, 0.09, 0.09, 0.15, 0.28])
    table.auto_set_font_size(False)
    table.set_fontsize(7.5)
    table.scale(1, 1.25)
    fig.text(0.06, 0.35, textwrap.fill("Normal values: " + doc["rom_normal_source"] + ". Angles: 0 straight, "
             "flexion positive, hyperextension negative; abduction away from the middle finger.", 110),
             fontsize=7)
    lines = ["Total active motion (" + doc["tam_source"] + "; excellent >= 100 %, good >= 75 %, "
             "fair >= 50 %, poor < 50 %):"]
    for f in _FINGERS:
        t = doc["tam"][f]
        if t["status"] != "ok":
            lines.append(f"  {f}: {t['status']} ({t['reason']})")
        else:
            grade = f"{t['percent_of_normal']:.0f} % of normal, {t['grade']}" if "grade" in t \
                else "MCP + IP, no ASSH grade for the thumb"
            low = "  (low confidence)" if t["low_confidence"] else ""
            lines.append(f"  {f}: {t['tam_deg']:.0f}°  {grade}{low}")
    lines[0] = textwrap.fill(lines[0], 90)
    fig.text(0.06, 0.31, "\n".join(lines), fontsize=8, va="top", family="monospace")
    pdf.savefig(fig)
    plt.close(fig)


def _page_angles(pdf, plt, doc: dict, m: Measured) -> None:
    fig, axes = plt.subplots(5, 1, figsize=_PAGE, sharex=True)
    for ax, finger in zip(axes, _FINGERS):
        for k, s in enumerate(ANGLES):
            if s.finger != finger or s.motion == "abduction":
                continue
            y, c = m.angles[:, k], m.confidence[:, k]
            line, = ax.plot(m.times, np.where(c >= LOW_CONFIDENCE, y, np.nan), lw=1.4,
                            label=f"{s.joint} {s.motion}")
            ax.plot(m.times, y, lw=0.8, alpha=0.3, color=line.get_color(), ls=":")
            r = doc["rom"][s.name]
            if r["status"] == "ok":
                ax.plot([r["min_time_s"], r["max_time_s"]], [r["min_deg"], r["max_deg"]], "v",
                        color=line.get_color(), ms=6, mec="black", mew=0.5)
        ax.set_ylabel(f"{finger} (°)")
        ax.axhline(0, color="grey", lw=0.5)
        ax.legend(fontsize=6, loc="upper right", ncol=3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"Angles over time: solid = confidence >= {LOW_CONFIDENCE}, dotted = every tracked "
                 "frame, triangles = the extremes in the ROM table", fontsize=9)
    pdf.savefig(fig)
    plt.close(fig)


def _summary_lines(doc: dict) -> list[str]:
    tap, opp, span, dims = doc["tapping"], doc["opposition"], doc["span"], doc["dimensions"]
    rel = " (relative)" if dims["relative"] else ""
    lines = [f"Hand length {dims['hand_length_mm']:.0f} mm, breadth {dims['hand_breadth_mm']:.0f} mm{rel}: "
             + dims["note"],
             "Finger lengths (mm): " + ", ".join(f"{k} {v:.0f}" for k, v in dims["finger_length_mm"].items()),
             f"Span (thumb to little tip): {span['span_mm']:.0f} mm{rel} at frame {span['frame']}"
             if span["status"] == "ok" else f"Span: {span['status']} ({span['reason']})"]
    for f, c in doc["composite_flexion"].items():
        lines.append(f"Composite flexion, {f} tip to distal palmar crease: {c['distance_mm']:.0f} mm{rel} "
                     f"at frame {c['frame']} (between keypoints: touching reads 1-2 cm)"
                     if c["status"] == "ok" else f"Composite flexion, {f}: {c['status']} ({c['reason']})")
    lines.append(f"Opposition ({opp['scale']}): {opp['score']}, {opp['place']}" if opp["status"] == "ok"
                 else f"Opposition: {opp['status']} ({opp['reason']})")
    if tap["status"] == "ok":
        lines.append(f"Finger tapping: {tap['taps']} taps at {tap['rate_hz']:.2f} Hz, amplitude "
                     f"{tap['amplitude_mm']:.0f} mm{rel}; amplitude change first to last "
                     f"{100 * tap['amplitude_decrement']['change_first_to_last']:+.0f} %, rate change "
                     f"{100 * tap['rate_decrement']['change_first_to_last']:+.0f} %")
    else:
        lines.append(f"Finger tapping: {tap['status']} ({tap['reason']})")
    for f in _FINGERS:
        t = doc["tremor"][f]
        lines.append(f"Tremor, {f} tip: {t['frequency_hz']:.1f} Hz, {t['amplitude_mm']:.2f} mm{rel} "
                     f"({100 * t['peak_share_of_band']:.0f} % of the band's power)" if t["status"] == "ok"
                     else f"Tremor, {f} tip: {t['status']} ({t['reason']})")
    return lines


def _snapshots(fig, doc: dict, m: Measured) -> None:
    """The fitted skeleton, projected as the camera saw it, at three chosen frames."""
    flexion = [k for k, s in enumerate(ANGLES) if s.motion == "flexion" and s.finger != "thumb"]
    total = np.nansum(m.angles[:, flexion], axis=1)
    tracked = np.flatnonzero(np.isfinite(m.angles).all(axis=1))
    if len(tracked) == 0:
        return
    picks = [("most flexed", tracked[np.argmax(total[tracked])]),
             ("most extended", tracked[np.argmin(total[tracked])])]
    if doc["span"]["status"] == "ok":
        picks.append(("widest span", int(np.flatnonzero(m.frames == doc["span"]["frame"])[0])))
    for n, (title, i) in enumerate(picks):
        ax = fig.add_axes((0.07 + 0.3 * n, 0.05, 0.26, 0.2))
        uv = m.keypoints[i, :, :2] / m.keypoints[i, :, 2:3]
        for a, b in KEYPOINT_BONES:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color="tab:brown", lw=1.5)
        ax.plot(uv[:, 0], uv[:, 1], "o", ms=2.5, color="black")
        ax.set_aspect("equal")
        ax.invert_yaxis()  # image y runs down
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{title}: frame {int(m.frames[i])}, {m.times[i]:.2f} s", fontsize=7)


def _page_summary(pdf, plt, doc: dict, m: Measured) -> None:
    fig = plt.figure(figsize=_PAGE)
    ax = fig.add_axes((0.1, 0.62, 0.85, 0.3))
    for f in _FINGERS:
        t = doc["tremor"][f]
        if t["status"] == "ok":
            ax.semilogy(t["spectrum"]["frequency_hz"], t["spectrum"]["power_mm2_per_hz"], label=f)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("fingertip power (mm²/Hz)")
    ax.set_title("Tremor: Welch spectrum of each fingertip's motion, 3-12 Hz", fontsize=10)
    if ax.lines:
        ax.legend(fontsize=7)
    else:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.text(0.5, 0.5, "not measurable: " + doc["tremor"]["index"]["reason"], ha="center",
                transform=ax.transAxes, fontsize=8, wrap=True)
    text = "\n".join(textwrap.fill(s, 100, subsequent_indent="    ") for s in _summary_lines(doc))
    fig.text(0.07, 0.55, text, fontsize=8, va="top")
    _snapshots(fig, doc, m)
    pdf.savefig(fig)
    plt.close(fig)


def _page_caveats(pdf, plt, doc: dict) -> None:
    fig = plt.figure(figsize=_PAGE)
    lines = ["Caveats"] + ["- " + textwrap.fill(c, 100, subsequent_indent="  ") for c in doc["caveats"]]
    c = doc["comparison"]
    if c is not None:
        lines += ["", f"Compared with {c['earlier']}"]
        if c["status"] != "ok":
            lines.append("  not compared: " + c["reason"])
        else:
            for name, r in c["rom"].items():
                if r["status"] == "ok":
                    low = "  (low confidence)" if r["low_confidence"] else ""
                    lines.append(f"  {name.replace('_', ' ')}: arc {r['arc_deg_change_deg']:+.0f}°, max "
                                 f"{r['max_deg_change_deg']:+.0f}°{low}")
            for f, t in c["tam"].items():
                if t["status"] == "ok":
                    lines.append(f"  {f} TAM {t['tam_change_deg']:+.0f}° "
                                 f"({t['grade_before']} -> {t['grade_now']})")
    fig.text(0.07, 0.95, "\n".join(lines), fontsize=7.5, va="top")
    pdf.savefig(fig)
    plt.close(fig)


def report_pdf(doc: dict, m: Measured) -> bytes:
    """doc: measures.json's content; m: its per-frame series -> the PDF's bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages

    buf = io.BytesIO()
    with PdfPages(buf, metadata={"Title": "vrmi hand measurements", "Creator": "vrmi measure"}) as pdf:
        _page_table(pdf, plt, doc)
        _page_angles(pdf, plt, doc, m)
        _page_summary(pdf, plt, doc, m)
        _page_caveats(pdf, plt, doc)
    return buf.getvalue()
