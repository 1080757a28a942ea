"""Regenerate the bundled sample logs from ``sample_logs/samples.toml``.

``python -m synth.samples [FOLDER]`` writes every log of the manifest into FOLDER (default: the
``sample_logs`` folder beside the manifest), each with the ``inssynth`` arguments listed for it.
"""

from __future__ import annotations

import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path

from synth.cli import main as inssynth

MANIFEST = Path(__file__).resolve().parents[1] / "sample_logs" / "samples.toml"


def manifest(path: Path = MANIFEST) -> list[tuple[str, list[str]]]:
    """``[(file name, inssynth arguments), ...]`` from the manifest."""
    doc = tomllib.loads(path.read_text())
    return [(entry["file"], list(entry["args"])) for entry in doc["log"]]


def regenerate(folder: Path, path: Path = MANIFEST) -> list[Path]:
    """Write every sample log into ``folder``; returns the paths written."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, args in manifest(path):
        out = folder / name
        code = inssynth(["-o", str(out), "--quiet", *args])
        if code != 0:
            raise RuntimeError(f"inssynth {' '.join(args)} exited with {code}")
        written.append(out)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    folder = Path(args[0]) if args else MANIFEST.parent
    for path in regenerate(folder):
        print(f"{path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
