"""The accuracy table (``replay.report.format_table``): a long row name does not widen it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from replay.logs import read_log
from replay.pipeline import ReplayConfig, replay_log
from replay.report import _name_parts, format_table
from replay.specs import load_spec

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_exp2.mcap"
#: the autopilot row's name on the PX4 SITL box log (``px4_sitl_iris_box.ulg``)
PX4_NAME = (
    "autopilot estimate (vehicle_attitude + vehicle_global_position (EKF2 instance 0: one EKF2"
    " instance (no estimator_selector_status)), velocity from vehicle_global_position)"
)


@pytest.mark.parametrize(
    ("name", "head", "rest"),
    [
        ("loose/baro/smoothed", "loose/baro/smoothed", ""),
        ("separate/baro/0.2Hz/kf/baro-in-outages", "separate/baro/0.2Hz/kf/baro-in-outages", ""),
        ("autopilot estimate", "autopilot estimate", ""),
        ("autopilot estimate (XKF1 C=0 + POS)", "autopilot estimate", "(XKF1 C=0 + POS)"),
        (
            "autopilot estimate; heights not compared: relative",
            "autopilot estimate",
            "heights not compared: relative",
        ),
        (
            "autopilot estimate (ATT + POS); attitude only (no valid position)",
            "autopilot estimate",
            "(ATT + POS); attitude only (no valid position)",
        ),
    ],
)
def test_a_name_is_cut_at_its_first_parenthesis_or_semicolon(name, head, rest):
    assert _name_parts(name) == (head, rest)


@pytest.fixture(scope="module")
def result():
    config = ReplayConfig(spec=load_spec("vn100"), schemes=("loose",))
    return replay_log(read_log(SAMPLE), config, name=str(SAMPLE))


def test_the_autopilot_rows_source_goes_below_it_and_the_columns_stay_narrow(result):
    loose = result.schemes["loose"]
    own = dataclasses.replace(loose, key="autopilot", name=PX4_NAME)
    plain = format_table(result)
    table = format_table(dataclasses.replace(result, schemes={"loose": loose, "autopilot": own}))
    lines = table.splitlines()
    head = next(i for i, line in enumerate(lines) if line.lstrip().startswith("scheme "))
    # the scheme column is as wide as "autopilot estimate", not as the whole name
    assert lines[head].index("verdict") == 2 + len("autopilot estimate") + 1
    row = next(i for i, line in enumerate(lines) if line.startswith("  autopilot estimate "))
    assert lines[row].index(" | ") == lines[head].index(" | ")  # its figures under the headings
    assert lines[row + 1].strip() == PX4_NAME.removeprefix("autopilot estimate ").strip()
    assert max(len(line) for line in lines if " | " in line) < 130  # the rows of figures
    # the other rows are as before but for the column's width
    loose_row = next(line for line in lines if line.startswith("  loose/baro "))
    plain_row = next(line for line in plain.splitlines() if line.startswith("  loose/baro "))
    assert loose_row.split() == plain_row.split()
