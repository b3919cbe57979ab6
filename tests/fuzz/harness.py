"""The contract every target is held to, the seeded short run, and the atheris entry point.

A target's input passes when the target returns or raises one of its allowed errors, within
TIME_LIMIT_S and MEMORY_LIMIT_MB. Anything else (a
RecursionError, KeyError, MemoryError, a failed invariant) is a Failure, named by its
exception and the innermost frame in src/vrmi: that is where a fix goes.

The short run (`make test`) replays each target's corpus and reproducers, then a few hundred
mutations of them from a seeded random.Random: the same inputs on every machine, in seconds.
The long run (bench/fuzz.py) runs `python -m fuzz TARGET [libFuzzer flags] [CORPUS...]`:
atheris, coverage-guided, which goes on past a Failure (saving one reproducer per signature),
so one run finds every bug it can reach rather than the first.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import resource
import shlex
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
CORPUS = HERE / "corpus"
CRASHES = HERE / "crashes"
TIME_LIMIT_S = 5.0  # per input; the slowest target (an upload) takes ~30 ms
# Per input, what it may add to the process's memory: an input is at most a few tens of KiB, so
# a decoder that needs a GiB for one lets any client take the machine's memory. (The long run's
# libFuzzer -rss_limit_mb, absolute, is the backstop.)
MEMORY_LIMIT_MB = 1024

# Pieces of the formats the targets read, which random bytes would take long to spell: the
# mutator inserts them (and the long run passes them as libFuzzer's -dict).
TOKENS = (b"[", b"]", b"{", b"}", b'"', b":", b",", b"null", b"true", b"-1", b"0", b"1e400",
          b"NaN", b"Infinity", b"-0.0", b"4294967296", b"\\u0000", b"\\ud800", b'"kind"',
          b'"hello"', b'"offer"', b'"ping"', b'"auth"', b'"stream"', b'"joint_names"',
          b'"moving"', b'"blob"', b'"size"', b'"sha256"', b'"fx"', b'"K"', b'"width"',
          b'"intrinsic_matrix"', b'"depth_unit"', b'"format"', b'"vrmi.session/1.1"',
          b"<depth>", b"<focal_length_x>", b"<!DOCTYPE r [<!ENTITY e 'x'>]>", b"&e;",
          b"\x01\x01", b"\x01\x02", b"\x01\x03", b"\x00\x00\x00\x00", b"\xff\xff\xff\xff",
          b"\x89PNG\r\n\x1a\n", b"IHDR", b"\xff\xd8\xff", b"RIFF", b"WEBP", b"\x89MCAP0\r\n")
_INTERESTING = (0, 1, 0x7F, 0x80, 0xFF, 0x7FFF, 0x8000, 0xFFFF, 0x10000, 0x7FFFFFFF, 0xFFFFFFFF)


@dataclass(frozen=True)
class Failure:
    target: str
    kind: str  # the exception's type, "Timeout" or "MemoryBound"
    where: str  # file:line function, the innermost frame in src/vrmi (else the innermost)
    message: str
    data: bytes

    @property
    def signature(self) -> tuple[str, str]:
        return self.kind, self.where

    def summary(self) -> str:
        return f"{self.target}: {self.kind} at {self.where}: {self.message}"


def _where(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "/src/vrmi/" in f.filename] or frames
    f = ours[-1]
    path = f.filename.split("/src/", 1)[-1]
    return f"{path}:{f.lineno} {f.name}"


class _Memory:
    """How much one input made the process grow: the peak resident set over the input, less the
    resident set before it. Linux resets the peak on request (/proc/self/clear_refs, "5"), so each
    input is measured alone, even after an earlier one passed the bound; elsewhere only growth
    of the process's lifetime peak is seen (ru_maxrss)."""

    def __init__(self) -> None:
        self.start = self._reset()

    @staticmethod
    def _status_mb(field: str) -> float | None:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return None

    def _reset(self) -> float:
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self.exact = True
            return self._status_mb("VmRSS") or 0.0
        except OSError:
            self.exact = False
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def grown_mb(self) -> float:
        peak = self._status_mb("VmHWM") if self.exact else None
        if peak is None:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return peak - self.start


def check(name: str, data: bytes) -> Failure | None:
    """One input through one target: None if it kept the contract."""
    from fuzz.targets import TARGETS

    target = TARGETS[name]
    memory, start = _Memory(), time.perf_counter()
    try:
        target.run(data)
    except target.allowed:
        pass
    except Exception as exc:  # the contract: nothing else may escape a decoder
        return Failure(name, type(exc).__name__, _where(exc), str(exc)[:300], data)
    elapsed, grown = time.perf_counter() - start, memory.grown_mb()
    # Memory first: it does not depend on how loaded the machine is, so the same input always
    # fails the same way.
    if grown > MEMORY_LIMIT_MB:
        return Failure(name, "MemoryBound", name, f"{grown:.0f} MB more memory for {len(data)} bytes", data)
    if elapsed > TIME_LIMIT_S:
        return Failure(name, "Timeout", name, f"{elapsed:.1f} s for {len(data)} bytes", data)
    return None


def inputs(folder: Path) -> list[bytes]:
    return [p.read_bytes() for p in sorted(folder.glob("*")) if p.is_file()] if folder.is_dir() else []


def mutate(data: bytes, rng: random.Random, corpus: list[bytes], max_len: int) -> bytes:
    """A few of libFuzzer's mutations, drawn from rng: bit flips, interesting integers, bytes
    and tokens inserted, ranges deleted or copied, a splice from another input, and a token
    repeated many times (deep nesting, huge counts)."""
    buf = bytearray(data)
    for _ in range(rng.choice((1, 1, 2, 3, 5))):
        op, pos = rng.randrange(9), rng.randrange(len(buf) + 1)
        if op == 0 and buf:
            buf[min(pos, len(buf) - 1)] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:
            size = rng.choice((1, 2, 4))
            buf[pos:pos + size] = (rng.choice(_INTERESTING) & (256**size - 1)).to_bytes(size, "little")
        elif op == 2:
            buf[pos:pos] = rng.randbytes(rng.randint(1, 8))
        elif op == 3 and buf:
            del buf[pos:pos + rng.randint(1, 16)]
        elif op == 4 and buf:
            start = rng.randrange(len(buf))
            buf[pos:pos] = buf[start:start + rng.randint(1, 64)]
        elif op == 5 and corpus:
            other = rng.choice(corpus)
            start = rng.randrange(len(other) + 1)
            buf[pos:] = other[start:start + rng.randint(1, 256)] + buf[pos:]
        elif op in (6, 7):
            buf[pos:pos] = rng.choice(TOKENS)
        elif op == 8:  # nesting first: every JSON reader here is recursive
            token = rng.choice((b"[", b'{"a":', rng.choice(TOKENS)))
            buf[pos:pos] = token * rng.choice((16, 256, 2048, 8192))
    return bytes(buf[:max_len])


def short_run(name: str, seed: int = 0, count: int | None = None,
              first_only: bool = False) -> tuple[int, list[Failure]]:
    """The target over its reproducers, its corpus and `count` seeded mutations of them (the
    target's short_inputs by default): (inputs run, one Failure per signature). first_only:
    stop at the first failure (a known bug's reproducer fails at once, and the slow inputs that
    a bug such as a decompression bomb makes are not run by the dozen)."""
    from fuzz.targets import TARGETS

    target = TARGETS[name]
    seeds = inputs(CRASHES / name) + inputs(CORPUS / name)
    rng = random.Random(f"{name}:{seed}")  # a str seed: the same stream whatever PYTHONHASHSEED
    batch = seeds + [mutate(rng.choice(seeds or [b""]), rng, seeds, target.max_len)
                     for _ in range(target.short_inputs if count is None else count)]
    failures: dict[tuple[str, str], Failure] = {}
    for n, data in enumerate(batch, 1):
        if (failure := check(name, data)) is not None:
            failures.setdefault(failure.signature, failure)
            if first_only:
                return n, [failure]
    return len(batch), list(failures.values())


def save(failure: Failure, folder: Path) -> Path:
    """The failure's input as a reproducer, named by its kind and content."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{failure.kind}-{hashlib.sha1(failure.data).hexdigest()[:12]}"
    path.write_bytes(failure.data)
    return path


def run_atheris(argv: list[str]) -> None:
    """atheris on one target: argv = [prog, TARGET, libFuzzer flags and corpus folders...].

    Each new failure signature's input is saved under $VRMI_FUZZ_CRASHES (default
    crashes/TARGET) and printed; the run goes on. $VRMI_FUZZ_STATS, when set, is a JSON file
    kept up to date with the inputs run and the failures, for bench/fuzz.py.
    """
    import atheris

    name = argv[1]
    crashes = Path(os.environ.get("VRMI_FUZZ_CRASHES", CRASHES / name))
    stats_path = os.environ.get("VRMI_FUZZ_STATS")
    seen: dict[tuple[str, str], dict] = {}
    state = {"inputs": 0, "written": 0.0}

    def write_stats() -> None:
        if stats_path:
            Path(stats_path).write_text(json.dumps({"target": name, "inputs": state["inputs"],
                                                    "failures": list(seen.values())}))
        state["written"] = time.monotonic()

    def one_input(data: bytes) -> None:
        state["inputs"] += 1
        failure = check(name, data)
        if failure is not None and failure.signature not in seen:
            path = save(failure, crashes)
            seen[failure.signature] = {"kind": failure.kind, "where": failure.where,
                                       "message": failure.message, "reproducer": str(path)}
            print(f"\n=== FAILURE {failure.summary()}\n    reproducer: {path}", file=sys.stderr, flush=True)
            write_stats()
        elif time.monotonic() - state["written"] > 1.0:
            write_stats()

    def mutator(data: bytes, max_size: int, seed: int) -> bytes:
        # libFuzzer's own mutations, and now and then this module's: its repeated tokens make
        # the thousand-deep nesting and the huge counts that libFuzzer's small steps never reach.
        rng = random.Random(seed)
        return mutate(data, rng, [], max_size) if rng.random() < 0.2 else atheris.Mutate(data, max_size)

    write_stats()
    # libFuzzer's -merge (and -fork) run the program again as argv[0] plus flags, through the
    # shell: argv[0] must be the command that reaches this target, not __main__.py's path.
    command = f"{shlex.quote(sys.executable)} -m fuzz {shlex.quote(name)}"
    atheris.Setup([command, *argv[2:]], one_input, custom_mutator=mutator)
    atheris.Fuzz()


def main(argv: list[str]) -> None:
    """python -m fuzz TARGET [libFuzzer flags] [CORPUS...] | --list (the targets, as JSON)."""
    if len(argv) < 2 or argv[1] in ("-h", "--help"):
        print(main.__doc__)
        return
    if argv[1] == "--list":
        from fuzz.targets import TARGETS

        print(json.dumps({n: {"entry": t.entry, "max_len": t.max_len} for n, t in TARGETS.items()}))
        return
    import atheris

    # Coverage for libFuzzer: the project's decoders and the MCAP library under them. pose/ is
    # left out: numba compiles its solver from the bytecode that instrumenting would change.
    with atheris.instrument_imports(include=["vrmi", "mcap"], exclude=["vrmi.pose"]):
        import fuzz.targets  # noqa: F401  (imports every decoder a target drives)
    run_atheris(argv)
