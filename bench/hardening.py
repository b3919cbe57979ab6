"""Issue 18's figures for the record: fuzzing, soak, crash and connection caps in one file,
out/bench/hardening.json.

    .venv/bin/python bench/hardening.py [--minutes 3] [--rooms 20] [--seed 0] [--reuse]

Runs, each as a subprocess writing its own output beside this one: bench/fuzz.py
(out/bench/fuzz.json: fuzz_inputs_total, fuzz_inputs_per_target_min, fuzz_unhandled_exceptions),
bench/soak.py (soak.json), bench/crash.py (crash.json), and bench/connections.py's
measure_max_connections() (its max_connections_held). A part whose script is absent (or that
fails) gives null figures; why is said on stdout and in hardening-notes.json, so that
hardening.json holds exactly the figures. --reuse takes the outputs already there (a part's
script is not run again when its output exists).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "out" / "bench"
KEYS = ["fuzz_inputs_total", "fuzz_inputs_per_target_min", "fuzz_unhandled_exceptions", "soak_rooms",
        "soak_minutes", "soak_latency_p99_ms", "soak_acknowledged_lost", "soak_relay_rss_growth_mb",
        "crash_kills", "crash_unreadable_sessions", "crash_uploads_not_resumed", "max_connections_held"]


def part(name: str, args: list[str], reuse: bool, notes: dict) -> dict | None:
    """Run bench/NAME.py args (its output out/bench/NAME.json) -> that output, or None (and why)."""
    script, output = HERE / f"{name}.py", OUT / f"{name}.json"
    if not script.exists():
        notes[name] = f"skipped: bench/{name}.py absent"
        return None
    if not (reuse and output.exists()):
        r = subprocess.run([sys.executable, str(script), *args])
        if r.returncode != 0:
            notes[name] = f"bench/{name}.py failed (exit status {r.returncode})"
            return None
    try:
        return json.loads(output.read_text())
    except (OSError, ValueError) as e:
        notes[name] = f"no readable {output.name}: {e}"
        return None


def connections(notes: dict) -> int | None:
    """bench/connections.py's measure_max_connections()["max_connections_held"], in a process of
    its own (it may hold thousands of descriptors)."""
    if not (HERE / "connections.py").exists():
        notes["connections"] = "skipped: bench/connections.py absent"
        return None
    code = "import json, connections; print(json.dumps(connections.measure_max_connections()))"
    r = subprocess.run([sys.executable, "-c", code], cwd=HERE, capture_output=True, text=True)
    try:
        held = json.loads(r.stdout.strip().splitlines()[-1])["max_connections_held"]
    except (IndexError, ValueError, KeyError, TypeError):
        notes["connections"] = (f"measure_max_connections() gave no max_connections_held "
                                f"(exit status {r.returncode}): {(r.stderr or r.stdout).strip()[-300:]}")
        return None
    return held


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="the soak's length")
    ap.add_argument("--rooms", type=int, default=20, help="the soak's live rooms")
    ap.add_argument("--seed", type=int, default=0, help="the crash runs' seed")
    ap.add_argument("--reuse", action="store_true", help="take the parts' outputs already there")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    notes: dict = {}
    fuzz = part("fuzz", [], args.reuse, notes) or {}
    soak = part("soak", ["--minutes", str(args.minutes), "--rooms", str(args.rooms)], args.reuse, notes) or {}
    crash = part("crash", ["--seed", str(args.seed)], args.reuse, notes) or {}
    result = {
        "fuzz_inputs_total": fuzz.get("fuzz_inputs_total"),
        "fuzz_inputs_per_target_min": fuzz.get("fuzz_inputs_per_target_min"),
        "fuzz_unhandled_exceptions": fuzz.get("fuzz_unhandled_exceptions"),
        "soak_rooms": soak.get("rooms"),
        "soak_minutes": soak.get("minutes"),
        "soak_latency_p99_ms": soak.get("latency_ms", {}).get("p99"),
        "soak_acknowledged_lost": soak.get("acknowledged_lost"),
        "soak_relay_rss_growth_mb": soak.get("relay", {}).get("rss_growth_mb"),
        "crash_kills": crash.get("kills"),
        "crash_unreadable_sessions": crash.get("unreadable_sessions"),
        "crash_uploads_not_resumed": crash.get("uploads_not_resumed"),
        "max_connections_held": connections(notes),
    }
    assert list(result) == KEYS
    if "impairment_unavailable" in soak:
        notes["soak_impairment"] = f"the soak ran without loss or delay: {soak['impairment_unavailable']}"
    if "serve" in crash:
        s = crash["serve"]
        notes["crash_serve"] = (f"{s['restarted']} restarts of the clinic's vrmi serve after kill -9: "
                                f"{s['missing_after_restart']} acknowledged records missing, "
                                f"{s['uploads_not_resumed']} of {s['interrupted_uploads']} interrupted "
                                "uploads not resumed")
    (OUT / "hardening.json").write_text(json.dumps(result, indent=2) + "\n")
    (OUT / "hardening-notes.json").write_text(json.dumps(notes, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    for k, v in notes.items():
        print(f"note: {k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
