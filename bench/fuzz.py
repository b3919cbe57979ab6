"""The long fuzz run: every target of tests/fuzz under atheris (coverage-guided libFuzzer), and
the page's JavaScript fuzzer when it is there; writes out/bench/fuzz.json.

    .venv/bin/python bench/fuzz.py [--seconds-per-target N] [--targets a,b] [--seed S]
                                   [--rss-limit-mb MB] [--timeout-s S] [--update-corpus]

Each target runs in its own process (`python -m fuzz TARGET`, tests/fuzz/harness.py) for N s
over its corpus (tests/fuzz/corpus/<target>), the reproducers of known crashes
(tests/fuzz/crashes/<target>) and what the runs before found (out/bench/fuzz/corpus/<target>).
A Python exception or a bound passed is saved (one reproducer per signature, under
out/bench/fuzz/crashes/<target>) and the run goes on; a hang past --timeout-s, a process past
--rss-limit-mb or a native crash ends the process (libFuzzer saves the input), and the target is
started again for the time it has left. --update-corpus merges the run's corpus into
tests/fuzz/corpus/<target>, minimized (libFuzzer -merge=1: only inputs that add coverage).

out/bench/fuzz.json (bench/hardening.py merges these keys; keep their names):
  fuzz_inputs_total           inputs run, all targets (the JS fuzzer's included)
  fuzz_inputs_per_target_min  the fewest any target ran
  fuzz_unhandled_exceptions   distinct failures (exception type and place, a hang, an OOM, a
                              native crash) over all targets; must be 0
  per_target                  {name: {entry, inputs, seconds, unhandled, failures [...]}}
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FUZZ = ROOT / "tests" / "fuzz"
OUT = ROOT / "out" / "bench"
WORK = OUT / "fuzz"
JS_FUZZER = ROOT / "tests" / "js" / "fuzz_wire.mjs"
RESTARTS = 5  # a target that keeps dying (hang, OOM, native crash) is not started again forever


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT / "tests"), str(ROOT / "src"),
                                                      env.get("PYTHONPATH")]))
    env.setdefault("GLOG_minloglevel", "2")
    env.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    return env


def _fuzz_command(target: str, *flags: str) -> list[str]:
    return [sys.executable, "-m", "fuzz", target, *flags]


def list_targets() -> dict[str, dict]:
    out = subprocess.run(_fuzz_command("--list"), env=_env(), cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def _dictionary(path: Path) -> Path:
    """harness.TOKENS as a libFuzzer -dict file."""
    code = ("from fuzz.harness import TOKENS\n"
            "print('\\n'.join('\"' + ''.join(f'\\\\x{b:02x}' for b in t) + '\"' for t in TOKENS))")
    text = subprocess.run([sys.executable, "-c", code], env=_env(), cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    path.write_text(text)
    return path


def _runs(log: str) -> int:
    """Inputs libFuzzer ran, from its status lines ("#1234 NEW ...", "Done 1234 runs")."""
    done = re.findall(r"^Done (\d+) runs", log, re.M)
    if done:
        return int(done[-1])
    counts = re.findall(r"^#(\d+)\s", log, re.M)
    return int(counts[-1]) if counts else 0


def _death(log: str, artifacts: Path, before: set[Path]) -> dict | None:
    """A libFuzzer-detected death (hang, OOM, native crash), with the input it saved."""
    saved = sorted(set(artifacts.glob("*")) - before)
    m = re.search(r"==\d+== ERROR: libFuzzer: ([\w-]+)|ALARM: working on the last Unit for (\d+) seconds"
                  r"|(out-of-memory) \(used: (\d+)Mb", log)
    if m is None and not saved:
        return None
    kind = next((g for g in (m.groups() if m else ()) if g and not g.isdigit()), "timeout" if m else "crash")
    return {"kind": kind, "where": "libFuzzer", "message": (m.group(0) if m else "process died"),
            "reproducer": str(saved[-1]) if saved else None}


def fuzz_target(name: str, info: dict, seconds: float, args: argparse.Namespace, dictionary: Path) -> dict:
    corpus, artifacts = WORK / "corpus" / name, WORK / "crashes" / name
    corpus.mkdir(parents=True, exist_ok=True)
    artifacts.mkdir(parents=True, exist_ok=True)
    seeds = [str(d) for d in (FUZZ / "corpus" / name, FUZZ / "crashes" / name) if d.is_dir()]
    stats = WORK / f"{name}.stats.json"
    env = _env() | {"VRMI_FUZZ_CRASHES": str(artifacts), "VRMI_FUZZ_STATS": str(stats),
                    "TMPDIR": str(WORK / "tmp")}
    (WORK / "tmp").mkdir(exist_ok=True)
    inputs, failures, start = 0, [], time.monotonic()
    for attempt in range(RESTARTS):
        left = seconds - (time.monotonic() - start)
        if left < 1:
            break
        before = set(artifacts.glob("*"))
        stats.unlink(missing_ok=True)
        flags = [f"-max_total_time={int(max(left, 1))}", f"-rss_limit_mb={args.rss_limit_mb}",
                 f"-timeout={args.timeout_s}", f"-max_len={info['max_len']}", f"-seed={args.seed + attempt}",
                 f"-artifact_prefix={artifacts}/", f"-dict={dictionary}", "-print_final_stats=1"]
        proc = subprocess.run(_fuzz_command(name, *flags, str(corpus), *seeds), env=env, cwd=ROOT,
                              capture_output=True, text=True, errors="replace")
        log = proc.stdout + proc.stderr
        (WORK / f"{name}.log").write_text(log)
        found = json.loads(stats.read_text()) if stats.exists() else {"inputs": 0, "failures": []}
        inputs += max(_runs(log), found["inputs"])
        failures += [f for f in found["failures"] if f not in failures]
        death = _death(log, artifacts, before) if proc.returncode else None
        if death is not None:
            failures.append(death)
        elif proc.returncode:
            failures.append({"kind": f"exit {proc.returncode}", "where": "harness",
                             "message": log.strip().splitlines()[-1:] or "", "reproducer": None})
            break
    if args.update_corpus:
        _merge(name, info, corpus)
    unique = {(f["kind"], f["where"]): f for f in failures}
    return {"entry": info["entry"], "inputs": inputs, "seconds": round(time.monotonic() - start, 1),
            "unhandled": len(unique), "failures": list(unique.values())}


def _merge(name: str, info: dict, corpus: Path) -> None:
    """tests/fuzz/corpus/<name> := the minimized union of itself and the run's corpus."""
    kept = FUZZ / "corpus" / name
    with tempfile.TemporaryDirectory() as tmp:
        merged = Path(tmp) / name
        merged.mkdir()
        subprocess.run(_fuzz_command(name, "-merge=1", f"-max_len={info['max_len']}", str(merged),
                                     str(kept), str(corpus)),
                       env=_env() | {"VRMI_FUZZ_CRASHES": str(WORK / "crashes" / name)}, cwd=ROOT,
                       capture_output=True, check=True)
        if any(merged.iterdir()):
            shutil.rmtree(kept, ignore_errors=True)
            shutil.copytree(merged, kept)


def fuzz_js(seconds: float) -> dict | None:
    """The page's codec under its own fuzzer (tests/js/fuzz_wire.mjs), when it exists."""
    if not JS_FUZZER.exists():
        return None
    proc = subprocess.run(["node", str(JS_FUZZER), "--seconds", str(int(seconds)), "--json"], cwd=ROOT,
                          capture_output=True, text=True)
    try:
        report = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        return {"entry": str(JS_FUZZER.relative_to(ROOT)), "inputs": 0, "per_target_min": 0, "unhandled": 1,
                "failures": [{"kind": f"exit {proc.returncode}", "where": "fuzz_wire.mjs",
                              "message": (proc.stderr or proc.stdout)[-300:], "reproducer": None}]}
    return {"entry": str(JS_FUZZER.relative_to(ROOT)), "inputs": int(report["inputs"]),
            "per_target_min": int(report["per_target_min"]), "unhandled": int(report["failures"]),
            "failures": report.get("details", [])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds-per-target", type=float, default=30.0)
    p.add_argument("--targets", help="comma-separated (default: all, and js_wire)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rss-limit-mb", type=int, default=2560,
                   help="libFuzzer's bound on the whole process (the harness bounds each input's growth)")
    p.add_argument("--timeout-s", type=int, default=10, help="libFuzzer's bound on one input")
    p.add_argument("--update-corpus", action="store_true")
    p.add_argument("--out", type=Path, default=OUT / "fuzz.json")
    args = p.parse_args(argv)
    targets = list_targets()
    chosen = args.targets.split(",") if args.targets else [*targets, "js_wire"]
    unknown = set(chosen) - set(targets) - {"js_wire"}
    if unknown:
        p.error(f"unknown targets {', '.join(sorted(unknown))}; known: {', '.join(targets)}, js_wire")
    WORK.mkdir(parents=True, exist_ok=True)
    dictionary = _dictionary(WORK / "tokens.dict")
    per_target: dict[str, dict] = {}
    for name in chosen:
        result = (fuzz_js(args.seconds_per_target) if name == "js_wire"
                  else fuzz_target(name, targets[name], args.seconds_per_target, args, dictionary))
        if result is None:
            print(f"{name}: absent ({JS_FUZZER.relative_to(ROOT)})", flush=True)
            continue
        per_target[name] = result
        print(f"{name}: {result['inputs']} inputs in {result.get('seconds', args.seconds_per_target)} s, "
              f"{result['unhandled']} unhandled", flush=True)
        for f in result["failures"]:
            print(f"   {f['kind']} at {f['where']}: {str(f['message'])[:200]} ({f.get('reproducer')})")
    mins = [r.get("per_target_min", r["inputs"]) for r in per_target.values()]
    report = {"fuzz_inputs_total": sum(r["inputs"] for r in per_target.values()),
              "fuzz_inputs_per_target_min": min(mins) if mins else 0,
              "fuzz_unhandled_exceptions": sum(r["unhandled"] for r in per_target.values()),
              "seconds_per_target": args.seconds_per_target, "per_target": per_target}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}: {report['fuzz_inputs_total']} inputs, "
          f"{report['fuzz_unhandled_exceptions']} unhandled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
