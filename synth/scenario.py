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

**Multirotors** (``vehicle = "multirotor"``; the default is ``"fixed_wing"``) fly on a velocity
vector in NED, not on speed and course, so that they can hover, and they command yaw on a channel
of their own::

    vehicle = "multirotor"
    [start]                     # a hover: no speed_mps, no angle_of_attack_deg
    lat_deg = 59.88
    lon_deg = 29.90
    height_msl_m = 23.0
    heading_deg = 0.0           # the initial yaw
    geoid_undulation_m = 17.0
    [[segment]]
    kind = "hover"              # duration_s: holds position and yaw
    [[segment]]
    kind = "yaw"                # angle_deg (+ clockwise from above), rate_dps (peak), ramp_s
    [[segment]]
    kind = "climb"              # to_height_m (msl), rate_mps (peak), ramp_s; straight up or down
    [[segment]]
    kind = "move"               # north_m, east_m, up_m (offset from where it is), speed_mps
                                # (peak), accel_mps2 (peak), yaw_deg (turned meanwhile; 0: held)

Each segment starts and ends in a hover. The velocity components and the yaw rate move by the
same quintic smoothsteps, so acceleration, jerk and yaw rate are continuous; a move ramps its
speed up at ``accel_mps2`` (peak), holds it, and ramps it down, along the straight line to the
offset. The attitude follows from the acceleration (``synth.trajectory``): the thrust axis, body
-Z, is along the required specific force, and yaw is the commanded one, so a move without
``yaw_deg`` at right angles to the heading flies sideways. Repeating (``duration_s``): heights
are absolute, moves and yaw turns relative.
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
VEHICLES = ("fixed_wing", "multirotor")
#: a multirotor's largest horizontal or vertical acceleration, m/s^2 (about 27 degrees of tilt)
MAX_MULTIROTOR_ACCEL = 0.5 * G0


class ScenarioError(ValueError):
    """A scenario is malformed or infeasible (says which file and segment)."""


@dataclass(frozen=True)
class Start:
    """Initial state: position, heading, speed; site constants (a multirotor: speed 0, hover)."""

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
    north_m: float = 0.0
    east_m: float = 0.0
    up_m: float = 0.0
    speed_mps: float = 3.0
    rate_dps: float = 30.0
    yaw_deg: float = 0.0


_KINDS = {
    "straight": {"duration_s"},
    "climb": {"to_height_m", "rate_mps", "ramp_s"},
    "turn": {"angle_deg", "bank_deg", "ramp_s"},
    "accelerate": {"to_speed_mps", "accel_mps2"},
}
_MULTIROTOR_KINDS = {
    "hover": {"duration_s"},
    "yaw": {"angle_deg", "rate_dps", "ramp_s"},
    "climb": {"to_height_m", "rate_mps", "ramp_s"},
    "move": {"north_m", "east_m", "up_m", "speed_mps", "accel_mps2", "yaw_deg"},
}
_MULTIROTOR_START = {"lat_deg", "lon_deg", "height_msl_m", "heading_deg", "geoid_undulation_m"}


@dataclass(frozen=True)
class Scenario:
    """A named start and its segments; ``duration_s`` None flies the segments once.

    ``vehicle`` is ``"fixed_wing"`` (coordinated flight on speed, climb and turn rate) or
    ``"multirotor"`` (velocity in NED and yaw; module docstring).
    """

    name: str
    start: Start
    segments: tuple[Segment, ...]
    duration_s: float | None = None
    description: str = ""
    vehicle: str = "fixed_wing"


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


@dataclass(frozen=True)
class MultirotorKinematics:
    """A multirotor scenario resolved into smooth channels on ``[0, duration_s]``.

    Attributes
    ----------
    velocity_n : tuple of 3 SmoothProfile
        North, east and down velocity, m/s (their derivatives: the acceleration, m/s^2, and the
        jerk, m/s^3, all continuous).
    yaw_rate : SmoothProfile
        Rate of the commanded yaw, rad/s (positive clockwise seen from above). The yaw is
        ``start.heading_deg`` plus its integral; roll and pitch follow from the acceleration.
    duration_s : float
        Length of the flight, s.
    """

    start: Start
    velocity_n: tuple[SmoothProfile, SmoothProfile, SmoothProfile]
    yaw_rate: SmoothProfile
    duration_s: float


#: what :func:`resolve` returns, by vehicle
AnyKinematics = Kinematics | MultirotorKinematics


def _segment_from_table(
    table: dict[str, Any], where: str, kinds: dict[str, set[str]] = _KINDS
) -> Segment:
    kind = table.get("kind")
    if kind not in kinds:
        raise ScenarioError(f"{where}: kind must be one of {sorted(kinds)}, got {kind!r}")
    extra = set(table) - kinds[kind] - {"kind"}
    if extra:
        raise ScenarioError(f"{where}: a {kind} segment takes {sorted(kinds[kind])}, not {extra}")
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
        "speed_mps": 0.0 < seg.speed_mps <= 20.0,
        "rate_dps": 0.0 < seg.rate_dps <= 180.0,
        "north_m/east_m/up_m": kind != "move"
        or math.hypot(seg.north_m, seg.east_m, seg.up_m) > 1e-3,
    }
    if kinds is _MULTIROTOR_KINDS:  # what the thrust can give
        checks["accel_mps2"] = 0.0 < seg.accel_mps2 <= MAX_MULTIROTOR_ACCEL
        checks["rate_mps/ramp_s (peak acceleration)"] = (
            kind != "climb"
            or SMOOTHSTEP_PEAK_SLOPE * seg.rate_mps / seg.ramp_s <= MAX_MULTIROTOR_ACCEL
        )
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
    vehicle = doc.get("vehicle", "fixed_wing")
    if vehicle not in VEHICLES:
        raise ScenarioError(f"{where}: vehicle must be one of {list(VEHICLES)}, got {vehicle!r}")
    multirotor = vehicle == "multirotor"
    start_table = doc.get("start")
    if not isinstance(start_table, dict):
        raise ScenarioError(f"{where}: missing [start] table")
    if multirotor and set(start_table) - _MULTIROTOR_START:
        raise ScenarioError(
            f"{where}: a multirotor starts in a hover: [start] takes "
            f"{sorted(_MULTIROTOR_START)}, not {set(start_table) - _MULTIROTOR_START}"
        )
    try:
        values = {k: float(v) for k, v in start_table.items()}
        start = Start(**({"speed_mps": 0.0} if multirotor else {}), **values)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{where}: [start]: {exc}") from None
    if multirotor and not -89.0 < start.lat_deg < 89.0:
        raise ScenarioError(f"{where}: [start] needs |lat_deg| < 89")
    if not multirotor and not (-89.0 < start.lat_deg < 89.0 and start.speed_mps > 1.0):
        raise ScenarioError(f"{where}: [start] needs |lat_deg| < 89 and speed_mps > 1")
    tables = doc.get("segment", [])
    if not isinstance(tables, list) or not tables:
        raise ScenarioError(f"{where}: needs at least one [[segment]]")
    kinds = _MULTIROTOR_KINDS if multirotor else _KINDS
    segments = tuple(
        _segment_from_table(t, f"{where}: segment {i + 1}", kinds) for i, t in enumerate(tables)
    )
    duration = doc.get("duration_s")
    return Scenario(
        name=str(doc.get("name", Path(where).stem)),
        start=start,
        segments=segments,
        duration_s=None if duration is None else float(duration),
        description=str(doc.get("description", "")),
        vehicle=vehicle,
    )


BUILTIN = ("paper", "multirotor")


def load_scenario(source: str | Path) -> Scenario:
    """A built-in scenario by name (``"paper"``, ``"multirotor"``) or a TOML file by path."""
    if isinstance(source, str) and source in BUILTIN:
        text = resources.files("synth").joinpath("scenarios", f"{source}.toml").read_text()
        return scenario_from_toml(text, f"scenario {source}")
    path = Path(source)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario: {exc.strerror}") from None
    return scenario_from_toml(text, str(path))


def _pulse(channel: ProfileBuilder, t0: float, total: float, peak: float, ramp: float) -> float:
    """Ramp ``channel`` from 0 at ``t0`` to +-peak, hold, ramp back; its integral is ``total``.

    Returns the end time (``t0`` when ``total`` is nil). A total too small for two full ramps
    lowers the peak instead.
    """
    if abs(total) < _MIN_DURATION:
        return t0
    hold = abs(total) / peak - ramp
    if hold < 0.0:  # too small for a full ramp: lower the peak instead
        hold, peak = 0.0, abs(total) / ramp
    level = math.copysign(peak, total)
    channel.move(t0, t0 + ramp, level)
    channel.move(t0 + ramp + hold, t0 + 2.0 * ramp + hold, 0.0)
    return t0 + 2.0 * ramp + hold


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
        self.t = _pulse(channel, self.t, total, peak, ramp)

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


class _Multirotor:
    """Mutable state while a multirotor's segments are laid out; ends every segment hovering."""

    def __init__(self, start: Start) -> None:
        self.t = 0.0
        self.height = start.height_msl_m
        self.velocity = tuple(ProfileBuilder(0.0, 0.0) for _ in range(3))  # north, east, down
        self.yaw_rate = ProfileBuilder(0.0, 0.0)

    def fly(self, seg: Segment) -> None:
        if seg.kind == "hover":
            self.t += seg.duration_s
        elif seg.kind == "yaw":
            total, peak = math.radians(seg.angle_deg), math.radians(seg.rate_dps)
            self.t = _pulse(self.yaw_rate, self.t, total, peak, seg.ramp_s)
        elif seg.kind == "climb":
            total = seg.to_height_m - self.height
            self.t = _pulse(self.velocity[2], self.t, -total, seg.rate_mps, seg.ramp_s)
            self.height = seg.to_height_m
        elif seg.kind == "move":
            self._move(seg)

    def _move(self, seg: Segment) -> None:
        """Along the straight line to the offset: speed up, cruise, slow down to a hover."""
        offset = (seg.north_m, seg.east_m, -seg.up_m)
        distance = math.hypot(*offset)
        peak = seg.speed_mps
        ramp = SMOOTHSTEP_PEAK_SLOPE * peak / seg.accel_mps2  # 0 -> peak at accel_mps2 (peak)
        cruise = distance / peak - ramp  # each ramp covers peak * ramp / 2
        if cruise < 0.0:  # too short to reach the speed: a lower peak, the same acceleration
            peak = math.sqrt(distance * seg.accel_mps2 / SMOOTHSTEP_PEAK_SLOPE)
            ramp, cruise = SMOOTHSTEP_PEAK_SLOPE * peak / seg.accel_mps2, 0.0
        t0 = self.t
        t_end = t0 + 2.0 * ramp + cruise
        for channel, component in zip(self.velocity, offset, strict=True):
            if component != 0.0:
                channel.move(t0, t0 + ramp, peak * component / distance)
                channel.move(t0 + ramp + cruise, t_end, 0.0)
        if seg.yaw_deg != 0.0:  # one smooth bump of yaw rate over the whole move
            mid = 0.5 * (t0 + t_end)
            self.yaw_rate.move(t0, mid, 2.0 * math.radians(seg.yaw_deg) / (t_end - t0))
            self.yaw_rate.move(mid, t_end, 0.0)
        self.t = t_end
        self.height += seg.up_m


def resolve(scenario: Scenario, duration_s: float | None = None) -> AnyKinematics:
    """Lay the segments out in time and return the smooth channels.

    Parameters
    ----------
    scenario : Scenario
    duration_s : float, optional
        Overrides ``scenario.duration_s``. Shorter than the segments: the flight is cut there;
        longer: the segment list is repeated (module docstring). None flies the segments once
        (or the scenario's own duration).

    Returns
    -------
    Kinematics or MultirotorKinematics
        By ``scenario.vehicle``; ``synth.trajectory`` evaluates either.
    """
    duration = duration_s if duration_s is not None else scenario.duration_s
    if duration is not None and not duration > 0.0:
        raise ScenarioError(f"{scenario.name}: duration must be > 0 s, got {duration}")
    flight: _Flight | _Multirotor
    if scenario.vehicle == "multirotor":
        flight = _Multirotor(scenario.start)
    else:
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
    total = flight.t if duration is None else duration
    if isinstance(flight, _Multirotor):
        north, east, down = (channel.build() for channel in flight.velocity)
        return MultirotorKinematics(
            start=scenario.start,
            velocity_n=(north, east, down),
            yaw_rate=flight.yaw_rate.build(),
            duration_s=total,
        )
    return Kinematics(
        start=scenario.start,
        speed=flight.speed.build(),
        climb_rate=flight.climb.build(),
        turn_rate=flight.turn.build(),
        duration_s=flight.t if duration is None else duration,
    )
