"""Scenarios as data: a start state and a list of manoeuvre segments, loaded from TOML.

A scenario file::

    name = "paper"
    [start]
    lat_deg = 55.5
    lon_deg = 38.1
    height_msl_m = 25.0
    heading_deg = 40.0
    speed_mps = 18.0
    geoid_undulation_m = 15.0   # constant, ellipsoid minus mean sea level; no geoid grid
    angle_of_attack_deg = 2.0   # pitch = flight-path angle + this
    [[segment]]
    kind = "straight"           # duration_s
    [[segment]]
    kind = "climb"              # to_height_m (msl), rate_mps (> 0), ramp_s
    [[segment]]
    kind = "turn"               # angle_deg (+ right / clockwise from above), bank_deg, ramp_s
    [[segment]]
    kind = "accelerate"         # to_speed_mps, accel_mps2 (peak)

Segments start and end in trimmed flight (level, wings level); every transition is a quintic
smoothstep of the climb rate, the turn rate or the speed, so rates and accelerations are continuous.
The vehicle flies coordinated: bank ``atan(v_horizontal * turn_rate / g0)``, no sideslip, no wind.

A flight longer than its segments (``duration_s``) **repeats the segment list** from the state it
reached: heights and speeds are absolute targets, turns relative, so the pattern goes on flying.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from synth.profile import SMOOTHSTEP_PEAK_SLOPE, ProfileBuilder, SmoothProfile

G0 = 9.80665  # m/s^2, for the coordinated-turn bank angle
_MIN_DURATION = 1e-9


class ScenarioError(ValueError):
    """A scenario is malformed or infeasible (says which file and segment)."""


@dataclass(frozen=True)
class Start:
    """Initial state: position, heading, speed; site constants."""

    lat_deg: float
    lon_deg: float
    height_msl_m: float
    heading_deg: float
    speed_mps: float
    geoid_undulation_m: float = 0.0
    angle_of_attack_deg: float = 0.0


@dataclass(frozen=True)
class Segment:
    """One manoeuvre. Unused parameters stay at their defaults."""

    kind: str
    duration_s: float = 0.0
    to_height_m: float = 0.0
    rate_mps: float = 1.0
    angle_deg: float = 0.0
    bank_deg: float = 15.0
    to_speed_mps: float = 0.0
    accel_mps2: float = 0.5
    ramp_s: float = 2.0


_KINDS = {
    "straight": {"duration_s"},
    "climb": {"to_height_m", "rate_mps", "ramp_s"},
    "turn": {"angle_deg", "bank_deg", "ramp_s"},
    "accelerate": {"to_speed_mps", "accel_mps2"},
}


@dataclass(frozen=True)
class Scenario:
    """A named start and its segments; ``duration_s`` None flies the segments once."""

    name: str
    start: Start
    segments: tuple[Segment, ...]
    duration_s: float | None = None
    description: str = ""


@dataclass(frozen=True)
class Kinematics:
    """The scenario resolved into three smooth channels on ``[0, duration_s]``.

    Attributes
    ----------
    speed : SmoothProfile
        Speed along the flight path, m/s.
    climb_rate : SmoothProfile
        Rate of climb (up positive), m/s.
    turn_rate : SmoothProfile
        Heading rate, rad/s (positive clockwise seen from above, i.e. towards east from north).
    duration_s : float
        Length of the flight, s.
    """

    start: Start
    speed: SmoothProfile
    climb_rate: SmoothProfile
    turn_rate: SmoothProfile
    duration_s: float


def _segment_from_table(table: dict[str, Any], where: str) -> Segment:
    kind = table.get("kind")
    if kind not in _KINDS:
        raise ScenarioError(f"{where}: kind must be one of {sorted(_KINDS)}, got {kind!r}")
    extra = set(table) - _KINDS[kind] - {"kind"}
    if extra:
        raise ScenarioError(f"{where}: a {kind} segment takes {sorted(_KINDS[kind])}, not {extra}")
    values: dict[str, float] = {}
    for key, value in table.items():
        if key == "kind":
            continue
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise ScenarioError(f"{where}: {key} must be a finite number, got {value!r}")
        values[key] = float(value)
    seg = Segment(kind=kind, **values)
    checks = {
        "duration_s": seg.duration_s >= 0.0,
        "rate_mps": seg.rate_mps > 0.0,
        "bank_deg": 0.0 < seg.bank_deg < 60.0,
        "accel_mps2": seg.accel_mps2 > 0.0,
        "ramp_s": seg.ramp_s > 0.0,
        "to_speed_mps": kind != "accelerate" or seg.to_speed_mps > 0.0,
    }
    bad = [name for name, ok in checks.items() if not ok]
    if bad:
        raise ScenarioError(f"{where}: out of range: {', '.join(bad)}")
    return seg


def scenario_from_toml(text: str, where: str = "<string>") -> Scenario:
    """Parse a scenario (see the module docstring)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
    start_table = doc.get("start")
    if not isinstance(start_table, dict):
        raise ScenarioError(f"{where}: missing [start] table")
    try:
        start = Start(**{k: float(v) for k, v in start_table.items()})
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{where}: [start]: {exc}") from None
    if not (-89.0 < start.lat_deg < 89.0 and start.speed_mps > 1.0):
        raise ScenarioError(f"{where}: [start] needs |lat_deg| < 89 and speed_mps > 1")
    tables = doc.get("segment", [])
    if not isinstance(tables, list) or not tables:
        raise ScenarioError(f"{where}: needs at least one [[segment]]")
    segments = tuple(
        _segment_from_table(t, f"{where}: segment {i + 1}") for i, t in enumerate(tables)
    )
    duration = doc.get("duration_s")
    return Scenario(
        name=str(doc.get("name", Path(where).stem)),
        start=start,
        segments=segments,
        duration_s=None if duration is None else float(duration),
        description=str(doc.get("description", "")),
    )


BUILTIN = ("paper",)


def load_scenario(source: str | Path) -> Scenario:
    """A built-in scenario by name (``"paper"``) or a TOML file by path."""
    if isinstance(source, str) and source in BUILTIN:
        text = resources.files("synth").joinpath("scenarios", f"{source}.toml").read_text()
        return scenario_from_toml(text, f"scenario {source}")
    path = Path(source)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario: {exc.strerror}") from None
    return scenario_from_toml(text, str(path))


class _Flight:
    """Mutable state while segments are laid out; ends every segment trimmed."""

    def __init__(self, start: Start) -> None:
        self.t = 0.0
        self.height = start.height_msl_m
        self.speed = ProfileBuilder(0.0, start.speed_mps)
        self.climb = ProfileBuilder(0.0, 0.0)
        self.turn = ProfileBuilder(0.0, 0.0)

    def pulse(self, channel: ProfileBuilder, total: float, peak: float, ramp: float) -> None:
        """Ramp a rate channel to +-peak, hold, ramp back, so that its integral is ``total``."""
        if abs(total) < _MIN_DURATION:
            return
        hold = abs(total) / peak - ramp
        if hold < 0.0:  # too small for a full ramp: lower the peak instead
            hold, peak = 0.0, abs(total) / ramp
        level = math.copysign(peak, total)
        t0 = self.t
        channel.move(t0, t0 + ramp, level)
        channel.move(t0 + ramp + hold, t0 + 2.0 * ramp + hold, 0.0)
        self.t = t0 + 2.0 * ramp + hold

    def fly(self, seg: Segment) -> None:
        if seg.kind == "straight":
            self.t += seg.duration_s
        elif seg.kind == "climb":
            total = seg.to_height_m - self.height
            if seg.rate_mps >= self.speed.last:
                raise ScenarioError(f"climb rate {seg.rate_mps} m/s exceeds the speed")
            self.pulse(self.climb, total, seg.rate_mps, seg.ramp_s)
            self.height = seg.to_height_m
        elif seg.kind == "turn":
            peak = G0 * math.tan(math.radians(seg.bank_deg)) / self.speed.last
            self.pulse(self.turn, math.radians(seg.angle_deg), peak, seg.ramp_s)
        elif seg.kind == "accelerate":
            dv = seg.to_speed_mps - self.speed.last
            if abs(dv) > _MIN_DURATION:
                span = SMOOTHSTEP_PEAK_SLOPE * abs(dv) / seg.accel_mps2
                self.speed.move(self.t, self.t + span, seg.to_speed_mps)
                self.t += span


def resolve(scenario: Scenario, duration_s: float | None = None) -> Kinematics:
    """Lay the segments out in time and return the smooth channels.

    Parameters
    ----------
    scenario : Scenario
    duration_s : float, optional
        Overrides ``scenario.duration_s``. Shorter than the segments: the flight is cut there;
        longer: the segment list is repeated (module docstring). None flies the segments once
        (or the scenario's own duration).
    """
    duration = duration_s if duration_s is not None else scenario.duration_s
    if duration is not None and not duration > 0.0:
        raise ScenarioError(f"{scenario.name}: duration must be > 0 s, got {duration}")
    flight = _Flight(scenario.start)
    while True:
        t_before = flight.t
        for seg in scenario.segments:
            flight.fly(seg)
            if duration is not None and flight.t >= duration:
                break
        if duration is None or flight.t >= duration:
            break
        if flight.t - t_before < 1.0:
            raise ScenarioError(f"{scenario.name}: one pass of the segments lasts under 1 s")
    return Kinematics(
        start=scenario.start,
        speed=flight.speed.build(),
        climb_rate=flight.climb.build(),
        turn_rate=flight.turn.build(),
        duration_s=flight.t if duration is None else duration,
    )
