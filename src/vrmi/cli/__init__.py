"""The `vrmi` command. Each subcommand lives in its own module with
``add_parser(subparsers)`` and ``run(args) -> int``.

Bad input ends in one line, "vrmi <command>: error: <thing>: <cause>", and
exit status 2; no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from vrmi import __version__
from vrmi.errors import VrmiError

COMMANDS = ["synth", "process", "evaluate", "export", "overlay", "texture", "reconstruct", "serve", "relay",
            "patient", "upload", "clinician", "audit", "worker", "measure"]


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's C++ start-up chatter
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # errors are ours to word
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    parser = argparse.ArgumentParser(prog="vrmi", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"vrmi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = {}
    for name in COMMANDS:
        module = importlib.import_module(f"vrmi.cli.{name}")
        module.add_parser(sub)
        modules[name] = module
    args = parser.parse_args(argv)
    try:
        return modules[args.command].run(args)
    except VrmiError as e:
        print(f"vrmi {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vrmi {args.command}: interrupted", file=sys.stderr)
        return 130
