"""python -m fuzz TARGET [libFuzzer flags] [CORPUS...] (with tests/ and src/ on PYTHONPATH)."""

import sys

from fuzz.harness import main

main(sys.argv)
