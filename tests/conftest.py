"""Shared test fixtures: seeded data, the real-data folder, hypothesis settings."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

# JIT compiles and file I/O make single examples slow now and then: no deadlines.
settings.register_profile("insreplay", deadline=None, derandomize=True)
settings.load_profile("insreplay")

ROOT = Path(__file__).resolve().parents[1]
REALDATA = ROOT.parent / "shared" / "realdata"
SAMPLE_LOGS = ROOT / "sample_logs"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """The shared real ArduPilot logs, or a skip saying why they are absent."""
    if not REALDATA.is_dir():
        pytest.skip(f"real logs not present at {REALDATA} (they live beside the repo, not in it)")
    return REALDATA
