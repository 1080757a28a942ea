"""The accuracy figures of fixed flights held to their goldens (``tests/golden_figures.py``)."""

from __future__ import annotations

import json

import pytest
from golden_figures import CASES, case_path, compare, figures, golden_file


@pytest.mark.parametrize("case", CASES)
def test_figures_match_their_golden(case, tmp_path):
    golden = json.loads(golden_file(case).read_text())
    moved = compare(golden, figures(case_path(case, tmp_path)))
    assert not moved, (
        f"{case}: figures moved from tests/golden (regenerate with "
        "`python tests/golden_figures.py` only if the change is meant, and say why):\n  "
        + "\n  ".join(moved)
    )


def test_compare_sees_a_moved_figure():
    golden = json.loads(golden_file(CASES[0]).read_text())
    moved = json.loads(json.dumps(golden))
    scheme = next(iter(moved["schemes"]))
    moved["schemes"][scheme]["rms"]["height_m"] *= 1.05
    assert compare(golden, moved) and not compare(golden, golden)
