"""vrmi evaluate: a session's errors against ground truth."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="compare a session with ground truth",
                       description="MPJPE, PA-MPJPE and 2D keypoint error of a session against "
                                   "a ground-truth folder written by `vrmi synth`.")
    p.add_argument("session")
    p.add_argument("--truth", required=True, help="folder written by vrmi synth")
    p.add_argument("-o", "--output", help="write the figures as JSON here")


def run(args) -> int:
    from vrmi.evaluate import evaluate
    from vrmi.files import write_atomic
    from vrmi.recording import open_session

    result = evaluate(open_session(args.session), args.truth)
    for k, v in result.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    if args.output:
        write_atomic(args.output, (json.dumps(result, indent=2) + "\n").encode())
    return 0
