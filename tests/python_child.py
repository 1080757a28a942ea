"""A Python child process running this checkout's code (for tests of what a process does at
its exit, or with numba settings of its own)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_python(code: str, timeout: float = 120.0, **env: str) -> subprocess.CompletedProcess:
    """``python -c code`` from the repository root, output captured as text; ``env`` added to
    this process's environment."""
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT), **env),
    )
