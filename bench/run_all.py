"""`make bench`: every benchmark, each writing out/bench/<name>.json.

    .venv/bin/python bench/run_all.py [name ...]
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# hardening runs bench/fuzz.py, bench/soak.py and bench/crash.py itself.
BENCHMARKS = ["pose", "process", "texture", "texture_budget", "live", "rgbd", "hardening", "clinic",
              "clinical", "patient_web", "doctor"]


def main(names: list[str]) -> int:
    failed = []
    for name in names or BENCHMARKS:
        script = HERE / f"{name}.py"
        if not script.exists():
            print(f"== {name}: no benchmark yet ({script.name} absent)")
            continue
        print(f"== {name}", flush=True)
        if subprocess.run([sys.executable, str(script)]).returncode:
            failed.append(name)
    if failed:
        print(f"benchmarks failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
