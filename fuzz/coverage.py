"""Coverage-guided fuzzing of one reader with atheris (libFuzzer over our Python code):
``python -m fuzz.coverage --reader tlog [--runs 10000] [--seconds 600]``.

The seed logs (:mod:`fuzz.corpus`) start the corpus; libFuzzer mutates them, guided by the
branches of ``replay`` each input reaches (the modules with numba kernels, :data:`COMPILED`,
are not instrumented, among them the bulk decoders: their callers are). An input fails as in
:func:`fuzz.harness.check`: anything but the tool's one-line error, a broken stream promise or
a printed warning. The first failure stops the run, and libFuzzer writes the input as
``crash-<sha1>`` in the current folder. Needs atheris (``pip install -e '.[fuzz]'``); the
mutation runs of ``python -m fuzz`` do not.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from fuzz.corpus import READERS, SEEDS, seed_path
from fuzz.harness import SUFFIX

#: modules with numba kernels, which cannot be instrumented (numba compiles their bytecode,
#: and would meet atheris's calls in it); their Python callers are
COMPILED = (
    "replay.earth",
    "replay.error_model",
    "replay.jit",
    "replay.kalman",
    "replay.loose_kernel",
    "replay.measurements",
    "replay.recording",
    "replay.rotation",
    "replay.separate",
    "replay.smoother",
    "replay.strapdown",
    "replay.timebase",
    "replay.formats.dataflash_bulk",
    "replay.formats.mavlink_bulk",
    "replay.formats.mcap_bulk",
    "replay.formats.ros2_cdr",
    "replay.formats.ulog_bulk",
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fuzz.coverage", description=__doc__.splitlines()[0])
    p.add_argument("--reader", choices=READERS, required=True)
    p.add_argument("--runs", type=int, default=10_000, help="inputs to try (default 10 000)")
    p.add_argument("--seconds", type=int, default=0, help="stop after this long (0: no limit)")
    args = p.parse_args(argv)
    try:
        import atheris
    except ImportError:
        print("python -m fuzz.coverage: needs atheris (pip install atheris)", file=sys.stderr)
        return 2
    with atheris.instrument_imports(include=["replay"], exclude=list(COMPILED)):
        import replay.logs  # noqa: F401  (instrumented: the readers and their helpers)
    from fuzz.harness import check

    scratch = Path(tempfile.mkdtemp(prefix="insreplay-atheris-"))
    corpus = scratch / "corpus"
    corpus.mkdir()
    for name in SEEDS[args.reader]:
        (corpus / name).write_bytes(seed_path(name).read_bytes())
    path = scratch / f"input{SUFFIX[args.reader]}"

    def one_input(data: bytes) -> None:
        path.write_bytes(data)
        outcome, message, _, _ = check(path)
        if outcome == "crash":
            raise RuntimeError(message)

    flags = [f"-atheris_runs={args.runs}", "-rss_limit_mb=4096", "-timeout=10"]
    if args.seconds:
        flags.append(f"-max_total_time={args.seconds}")
    atheris.Setup([sys.argv[0], *flags, str(corpus)], one_input)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main())
