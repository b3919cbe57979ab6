"""vrmi synth: render the embedded sample (video + ground truth)."""

from __future__ import annotations

from vrmi.cli.progress import Progress


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="render the synthetic sample with ground truth",
                       description="Render a few seconds of the hand model moving, with skin, "
                                   "lighting and a background, plus ground truth.")
    p.add_argument("-o", "--output", required=True, help="folder to write (replaced whole)")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--side", choices=["right", "left"], default="right")
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    from vrmi.synth import synthesize

    progress = Progress()
    out = synthesize(args.output, args.seconds, args.fps, args.side, args.seed,
                     progress=lambda i, n: progress("render", i, n))
    print(f"sample written to {out}")
    return 0
