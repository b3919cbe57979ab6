"""vrmi measure: clinical measurements of a session (docs/measures.md)."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("measure", help="joint angles, range of motion, tremor and a report",
                       description="Joint angles per frame with their confidence, range of motion, "
                                   "total active motion, opposition, span, hand size, tremor and "
                                   "finger tapping of a session: measures.json, angles.csv and "
                                   "report.pdf in the output folder.")
    p.add_argument("session", help="a session written by vrmi process")
    p.add_argument("-o", "--output", default="measures", help="output folder (default: measures)")
    p.add_argument("--compare", metavar="EARLIER",
                   help="an earlier session of the same hand: adds the change")
    p.add_argument("--mano", help="the MANO pickle, for a session fitted with MANO")


def run(args) -> int:
    from vrmi.pipeline.measure import run_measure

    doc = run_measure(args.session, args.output, args.compare, args.mano)
    print(f"{args.output}: measures.json, angles.csv, report.pdf ({doc['frames']['tracked']} of "
          f"{doc['frames']['total']} frames tracked)")
    c = doc["comparison"]
    if c is not None and c["status"] != "ok":
        print(f"not compared with {c['earlier']}: {c['reason']}")
    return 0
