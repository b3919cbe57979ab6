"""Coverage-guided fuzzing of every decoder that takes bytes from outside (issue 18).

targets.py: one function per decoder, each fed one input; harness.py: the contract they are
held to, the seeded short run (`make test`, tests/test_fuzz.py) and the atheris entry point
(`python -m fuzz TARGET [libFuzzer flags]`, which bench/fuzz.py runs for the long run).
corpus/<target>/: the seed inputs, kept small; crashes/<target>/: inputs that broke the
contract, kept as reproducers until the code is fixed (they stay as regression inputs).
"""
