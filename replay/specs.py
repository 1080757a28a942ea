"""Sensor specifications: frozen dataclasses in SI units, built once from datasheet units.

The synthesizer draws sensor errors from a spec; the filters build Q and R from one (not
necessarily the same one, for mis-tuning studies). A spec file is TOML whose keys name a quantity
and its unit, ``<quantity>_<unit>``: ``bias_sigma_degph = 10``, ``noise_density_ug_rthz = 140``,
``drift_tau_s = 100``. Every quantity is converted to SI exactly once, here. A file may start from a
preset with ``base = "vn100"`` (the default) or ``base = "ideal"`` and override single quantities.

Error models (paper eqs. 1-5, ``docs/paper.md``)::

    gyro_meas  = omega + bias + drift_gm + white     (per body axis)
    accel_meas = f     + bias + drift_gm + white
    baro_alt   = H + dH_dyn_gm + white               (written as pressure through the ISA)
    gnss_pos   = pos + sv_error + gm                 (per NED axis, m)
    gnss_vel   = vel + systematic + gm               (per NED axis, m/s)
    mag_b      = mat_nb' field_n + hard_iron (+ gm) + white   (per body axis, T; [mag], optional)

Magnetic fields are given in ``ut`` (microtesla), ``nt``, ``mgauss`` or ``gauss`` (1 mGauss =
0.1 uT) and held in tesla. A spec whose files have no ``[mag]`` section has ``mag = None``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

G0 = 9.80665  # m/s^2 per g, for mg / ug units

#: unit suffix -> (dimension, factor to SI)
UNITS: dict[str, tuple[str, float]] = {
    "mps2": ("accel", 1.0),
    "mg": ("accel", 1e-3 * G0),
    "g": ("accel", G0),
    "ug": ("accel", 1e-6 * G0),
    "radps": ("rate", 1.0),
    "degps": ("rate", math.pi / 180.0),
    "degph": ("rate", math.pi / 180.0 / 3600.0),
    "mps2_rthz": ("accel_density", 1.0),
    "ug_rthz": ("accel_density", 1e-6 * G0),
    "mps_rthr": ("accel_density", 1.0 / 60.0),  # velocity random walk, m/s/sqrt(h)
    "radps_rthz": ("rate_density", 1.0),
    "degps_rthz": ("rate_density", math.pi / 180.0),
    "deg_rthr": ("rate_density", math.pi / 180.0 / 60.0),  # angle random walk, deg/sqrt(h)
    "m": ("length", 1.0),
    "mps": ("speed", 1.0),
    "s": ("time", 1.0),
    "hz": ("frequency", 1.0),
    "t": ("field", 1.0),
    "ut": ("field", 1e-6),
    "nt": ("field", 1e-9),
    "gauss": ("field", 1e-4),
    "mgauss": ("field", 1e-7),
}

SpecSource = Literal["vn100", "ideal"] | str | Path


class SpecError(ValueError):
    """A sensor specification file is malformed (says which file and key)."""


@dataclass(frozen=True)
class GaussMarkovSpec:
    """First-order Gauss-Markov process ``dx/dt = -x/tau + sqrt(2/tau) sigma w``.

    Attributes
    ----------
    sigma : float
        Stationary standard deviation, in the unit of the process (SI).
    tau_s : float
        Correlation time, s (> 0).
    """

    sigma: float
    tau_s: float

    def __post_init__(self) -> None:
        if not (self.sigma >= 0.0 and self.tau_s > 0.0 and math.isfinite(self.tau_s)):
            raise SpecError(f"Gauss-Markov needs sigma >= 0 and 0 < tau < inf, got {self}")


@dataclass(frozen=True)
class InertialSensorSpec:
    """One triad (accelerometer or gyro), the same on each axis.

    Attributes
    ----------
    bias_sigma : float
        In-run bias stability, 1-sigma per axis (m/s^2 or rad/s). Drawn once per run from
        ``N(0, bias_sigma^2)``, or used as a fixed value, per ``ImuSpec.bias_mode``.
    drift : GaussMarkovSpec
        Correlated drift (m/s^2 or rad/s).
    noise_density : float
        White noise density (m/s^2/sqrt(Hz) or rad/s/sqrt(Hz)); the per-sample sigma of an
        interval-average sample at rate f is ``noise_density * sqrt(f)``.
    range : float
        Full scale, +- per axis (m/s^2 or rad/s): the sensor reads no more (inf: not stated).
    """

    bias_sigma: float
    drift: GaussMarkovSpec
    noise_density: float
    range: float = math.inf

    def noise_sigma(self, rate_hz: float) -> float:
        """White-noise standard deviation of one sample at ``rate_hz`` (SI)."""
        return self.noise_density * math.sqrt(rate_hz)


@dataclass(frozen=True)
class ImuSpec:
    """Strapdown IMU: sample rate and the two triads."""

    rate_hz: float
    accel: InertialSensorSpec
    gyro: InertialSensorSpec
    bias_mode: Literal["random", "fixed"] = "random"


@dataclass(frozen=True)
class BaroSpec:
    """Barometric altimeter, errors expressed in altitude (m)."""

    rate_hz: float
    dynamic_error: GaussMarkovSpec
    noise_sigma_m: float


@dataclass(frozen=True)
class GnssSpec:
    """GNSS receiver position and velocity errors, per NED axis.

    ``position_sv_mode`` reads the paper's satellite-segment error either as drawn anew each epoch
    (``"epoch"``, the default) or as one random constant per run (``"run"``).
    """

    rate_hz: float
    position_sv_sigma_m: float
    position_gm: GaussMarkovSpec
    velocity_sys_sigma_mps: float
    velocity_gm: GaussMarkovSpec
    position_sv_mode: Literal["epoch", "run"] = "epoch"

    @property
    def position_sigma_m(self) -> float:
        """Total 1-sigma position error per axis, m."""
        return math.hypot(self.position_sv_sigma_m, self.position_gm.sigma)

    @property
    def velocity_sigma_mps(self) -> float:
        """Total 1-sigma velocity error per axis, m/s."""
        return math.hypot(self.velocity_sys_sigma_mps, self.velocity_gm.sigma)


@dataclass(frozen=True)
class MagSpec:
    """Three-axis magnetometer, after its calibration, the same on each body axis.

    Attributes
    ----------
    rate_hz : float
        Sample rate, Hz.
    noise_sigma : float
        White noise of one sample, T (1 sigma per axis).
    hard_iron_sigma : float
        Residual hard iron (the offset the calibration left), T, 1 sigma per axis: drawn once
        per run from ``N(0, hard_iron_sigma^2)``.
    hard_iron_drift : GaussMarkovSpec or None
        A slow change of the hard iron over the flight (T), or None for none.
    """

    rate_hz: float
    noise_sigma: float
    hard_iron_sigma: float
    hard_iron_drift: GaussMarkovSpec | None = None

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0.0 and self.noise_sigma >= 0.0 and self.hard_iron_sigma >= 0.0):
            raise SpecError(f"mag needs rate > 0 and sigmas >= 0, got {self}")


@dataclass(frozen=True)
class SensorSpec:
    """The sensor set of one vehicle (``mag`` None: the vehicle has no magnetometer)."""

    name: str
    imu: ImuSpec
    baro: BaroSpec
    gnss: GnssSpec
    mag: MagSpec | None = None

    def to_datasheet(self) -> str:
        """The spec printed back in datasheet units (mg, deg/h, ug/sqrt(Hz), deg/s/sqrt(Hz))."""
        a, g, imu = self.imu.accel, self.imu.gyro, self.imu
        d = 180.0 / math.pi
        lines = [
            f"sensor spec {self.name!r}",
            f"  IMU {imu.rate_hz:g} Hz, biases {imu.bias_mode}",
            f"    accel bias {a.bias_sigma / G0 * 1e3:.4g} mg,"
            f" drift {a.drift.sigma / G0 * 1e3:.4g} mg"
            f" / {a.drift.tau_s:g} s, noise {a.noise_density / G0 * 1e6:.4g} ug/rtHz"
            f" ({a.noise_sigma(imu.rate_hz):.4g} m/s^2 per sample), range +-{a.range / G0:.4g} g",
            f"    gyro  bias {g.bias_sigma * d * 3600:.4g} deg/h, drift"
            f" {g.drift.sigma * d * 3600:.4g} deg/h / {g.drift.tau_s:g} s, noise"
            f" {g.noise_density * d:.4g} deg/s/rtHz ({g.noise_sigma(imu.rate_hz):.4g} rad/s per"
            f" sample), range +-{g.range * d:.4g} deg/s",
            f"  baro {self.baro.rate_hz:g} Hz, dynamic error {self.baro.dynamic_error.sigma:g} m /"
            f" {self.baro.dynamic_error.tau_s:g} s, noise {self.baro.noise_sigma_m:g} m",
            f"  GNSS {self.gnss.rate_hz:g} Hz, position sv {self.gnss.position_sv_sigma_m:g} m"
            f" ({self.gnss.position_sv_mode}) + GM {self.gnss.position_gm.sigma:g} m /"
            f" {self.gnss.position_gm.tau_s:g} s, velocity systematic"
            f" {self.gnss.velocity_sys_sigma_mps:g} m/s + GM {self.gnss.velocity_gm.sigma:g} m/s /"
            f" {self.gnss.velocity_gm.tau_s:g} s",
        ]
        if self.mag is not None:
            m, ut = self.mag, 1e6
            drift = (
                ""
                if m.hard_iron_drift is None
                else f", hard-iron drift {m.hard_iron_drift.sigma * ut:g} uT /"
                f" {m.hard_iron_drift.tau_s:g} s"
            )
            lines.append(
                f"  mag {m.rate_hz:g} Hz, noise {m.noise_sigma * ut:g} uT per sample, residual"
                f" hard iron {m.hard_iron_sigma * ut:g} uT per axis{drift}"
            )
        return "\n".join(lines)


# --- parsing --------------------------------------------------------------------------------

_SECTIONS: dict[str, dict[str, tuple[str, ...]]] = {
    # section -> quantity -> admissible dimensions
    "imu": {"rate": ("frequency",)},
    "imu.accel": {
        "bias_sigma": ("accel",),
        "drift_sigma": ("accel",),
        "drift_tau": ("time",),
        "noise_density": ("accel_density",),
        "noise_sigma": ("accel",),
        "range": ("accel",),
    },
    "imu.gyro": {
        "bias_sigma": ("rate",),
        "drift_sigma": ("rate",),
        "drift_tau": ("time",),
        "noise_density": ("rate_density",),
        "noise_sigma": ("rate",),
        "range": ("rate",),
    },
    "baro": {
        "rate": ("frequency",),
        "dynamic_sigma": ("length",),
        "dynamic_tau": ("time",),
        "noise_sigma": ("length",),
    },
    "gnss": {
        "rate": ("frequency",),
        "position_sv_sigma": ("length",),
        "position_gm_sigma": ("length",),
        "position_gm_tau": ("time",),
        "velocity_sys_sigma": ("speed",),
        "velocity_gm_sigma": ("speed",),
        "velocity_gm_tau": ("time",),
    },
    "mag": {
        "rate": ("frequency",),
        "noise_sigma": ("field",),
        "hard_iron_sigma": ("field",),
        "hard_iron_drift_sigma": ("field",),
        "hard_iron_drift_tau": ("time",),
    },
}
_WORDS = {"imu": ("bias_mode",), "gnss": ("position_sv_mode",)}


def _split_key(key: str) -> tuple[str, str] | None:
    """``"bias_sigma_degph"`` -> ``("bias_sigma", "degph")``; the longest matching unit wins."""
    for unit in sorted(UNITS, key=len, reverse=True):
        if key.endswith("_" + unit):
            return key[: -len(unit) - 1], unit
    return None


def _parse_section(table: Mapping[str, Any], section: str, where: str) -> dict[str, float | str]:
    """Convert one TOML table to ``{quantity: SI value}`` (and the word-valued options)."""
    quantities = _SECTIONS[section]
    words = _WORDS.get(section, ())
    sub = {name.rsplit(".", 1)[-1] for name in _SECTIONS if name.startswith(section + ".")}
    out: dict[str, float | str] = {}
    for key, value in table.items():
        if key in sub:
            continue
        if key in words:
            out[key] = str(value)
            continue
        split = _split_key(key)
        if split is None or split[0] not in quantities:
            raise SpecError(f"{where}: unknown key [{section}] {key!r}")
        quantity, unit = split
        dim, factor = UNITS[unit]
        if dim not in quantities[quantity]:
            raise SpecError(f"{where}: [{section}] {key!r}: unit {unit!r} is not a {quantity} unit")
        if quantity in out:
            raise SpecError(f"{where}: [{section}] {quantity} is given twice")
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise SpecError(f"{where}: [{section}] {key!r} must be a finite number, got {value!r}")
        out[quantity] = float(value) * factor
    return out


def _flatten(doc: Mapping[str, Any], where: str) -> dict[str, dict[str, float | str]]:
    """Parse every known section of a TOML document into SI quantities."""
    unknown = set(doc) - {"name", "base", "imu", "baro", "gnss", "mag"}
    if unknown:
        raise SpecError(f"{where}: unknown top-level keys {sorted(unknown)}")
    parsed: dict[str, dict[str, float | str]] = {}
    for section in _SECTIONS:
        table: Any = doc
        for part in section.split("."):
            table = table.get(part, {}) if isinstance(table, Mapping) else {}
        if not isinstance(table, Mapping):
            raise SpecError(f"{where}: [{section}] must be a table")
        parsed[section] = _parse_section(table, section, where)
    return parsed


def _triad(q: Mapping[str, float | str], rate_hz: float, where: str) -> InertialSensorSpec:
    if "noise_density" in q and "noise_sigma" in q:
        raise SpecError(f"{where}: give noise_density or noise_sigma (per sample), not both")
    density = (
        q["noise_density"] if "noise_density" in q else float(q["noise_sigma"]) / math.sqrt(rate_hz)
    )
    return InertialSensorSpec(
        bias_sigma=float(q["bias_sigma"]),
        drift=GaussMarkovSpec(float(q["drift_sigma"]), float(q["drift_tau"])),
        noise_density=float(density),
        range=float(q.get("range", math.inf)),
    )


def _build(name: str, p: Mapping[str, Mapping[str, float | str]], where: str) -> SensorSpec:
    """Assemble the dataclasses from SI quantities; a missing quantity is an error."""
    try:
        rate = float(p["imu"]["rate"])
        imu = ImuSpec(
            rate_hz=rate,
            accel=_triad(p["imu.accel"], rate, where),
            gyro=_triad(p["imu.gyro"], rate, where),
            bias_mode=str(p["imu"].get("bias_mode", "random")),  # type: ignore[arg-type]
        )
        b, g = p["baro"], p["gnss"]
        baro = BaroSpec(
            rate_hz=float(b["rate"]),
            dynamic_error=GaussMarkovSpec(float(b["dynamic_sigma"]), float(b["dynamic_tau"])),
            noise_sigma_m=float(b["noise_sigma"]),
        )
        gnss = GnssSpec(
            rate_hz=float(g["rate"]),
            position_sv_sigma_m=float(g["position_sv_sigma"]),
            position_gm=GaussMarkovSpec(float(g["position_gm_sigma"]), float(g["position_gm_tau"])),
            velocity_sys_sigma_mps=float(g["velocity_sys_sigma"]),
            velocity_gm=GaussMarkovSpec(float(g["velocity_gm_sigma"]), float(g["velocity_gm_tau"])),
            position_sv_mode=str(g.get("position_sv_mode", "epoch")),  # type: ignore[arg-type]
        )
        mag = _mag(p["mag"])
    except KeyError as exc:
        raise SpecError(f"{where}: missing quantity {exc.args[0]!r}") from None
    except SpecError as exc:
        raise SpecError(f"{where}: {exc}") from None
    if imu.bias_mode not in ("random", "fixed"):
        raise SpecError(f"{where}: imu.bias_mode must be 'random' or 'fixed'")
    if gnss.position_sv_mode not in ("epoch", "run"):
        raise SpecError(f"{where}: gnss.position_sv_mode must be 'epoch' or 'run'")
    for label, rate_hz in (("imu", imu.rate_hz), ("baro", baro.rate_hz), ("gnss", gnss.rate_hz)):
        if not rate_hz > 0.0:
            raise SpecError(f"{where}: {label} rate must be > 0")
    return SensorSpec(name=name, imu=imu, baro=baro, gnss=gnss, mag=mag)


def _mag(q: Mapping[str, float | str]) -> MagSpec | None:
    """The magnetometer of a ``[mag]`` section, or None when no file of the chain has one."""
    if not q:
        return None
    drift_keys = {"hard_iron_drift_sigma", "hard_iron_drift_tau"} & set(q)
    if len(drift_keys) == 1:
        raise SpecError("[mag] give hard_iron_drift_sigma and hard_iron_drift_tau together")
    drift = (
        GaussMarkovSpec(float(q["hard_iron_drift_sigma"]), float(q["hard_iron_drift_tau"]))
        if drift_keys
        else None
    )
    return MagSpec(
        rate_hz=float(q["rate"]),
        noise_sigma=float(q["noise_sigma"]),
        hard_iron_sigma=float(q["hard_iron_sigma"]),
        hard_iron_drift=drift,
    )


def _overlay(
    base: Mapping[str, Mapping[str, float | str]], own: Mapping[str, Mapping[str, float | str]]
) -> dict[str, dict[str, float | str]]:
    """``own`` quantities over ``base``; a noise given either way replaces both forms."""
    merged: dict[str, dict[str, float | str]] = {}
    for section in _SECTIONS:
        merged[section] = dict(base.get(section, {}))
        if {"noise_density", "noise_sigma"} & set(own[section]):
            merged[section].pop("noise_density", None)
            merged[section].pop("noise_sigma", None)
        merged[section].update(own[section])
    return merged


def _resolved(
    doc: Mapping[str, Any], where: str, depth: int = 0
) -> dict[str, dict[str, float | str]]:
    """A document's quantities over those of its base preset, following the chain of bases."""
    own = _flatten(doc, where)
    if doc.get("name") == "vn100" and "base" not in doc:
        return _overlay({}, own)
    base_name = str(doc.get("base", "vn100"))
    if base_name not in PRESETS:
        raise SpecError(f"{where}: unknown base {base_name!r} (presets: {', '.join(PRESETS)})")
    if depth > len(PRESETS):
        raise SpecError(f"{where}: the chain of bases loops")
    text = resources.files("replay").joinpath("specs", f"{base_name}.toml").read_text()
    return _overlay(_resolved(tomllib.loads(text), f"preset {base_name}", depth + 1), own)


def spec_from_toml(text: str, where: str = "<string>") -> SensorSpec:
    """Build a spec from TOML text (see the module docstring for the key scheme)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{where}: not valid TOML: {exc}") from None
    return _build(str(doc.get("name", Path(where).stem)), _resolved(doc, where), where)


PRESETS = ("vn100", "ideal", "mems")


def _source_text(source: SpecSource) -> tuple[str, str]:
    """(TOML text, where) of a preset by name or a spec file by path."""
    if isinstance(source, str) and source in PRESETS:
        text = resources.files("replay").joinpath("specs", f"{source}.toml").read_text()
        return text, f"preset {source}"
    path = Path(source)
    try:
        return path.read_text(), str(path)
    except OSError as exc:
        raise SpecError(f"{path}: cannot read sensor spec: {exc.strerror}") from None


def load_spec(source: SpecSource) -> SensorSpec:
    """A preset by name (``"vn100"``, ``"ideal"``) or a TOML spec file by path."""
    return spec_from_toml(*_source_text(source))


def spec_with(source: SpecSource, values: Mapping[str, float]) -> SensorSpec:
    """The spec of ``source`` with some quantities replaced, for sweeps.

    Parameters
    ----------
    source : str or Path
        A preset name or a spec file, as for :func:`load_spec`.
    values : mapping
        ``"section.quantity"`` -> value in SI units; the names are those of the TOML keys
        without their unit: ``gnss.position_gm_sigma`` (m), ``baro.noise_sigma`` (m),
        ``imu.accel.noise_density`` (m/s^2/sqrt(Hz)), ``imu.gyro.drift_tau`` (s).

    Raises
    ------
    SpecError
        An unknown section or quantity, or a value that is not a finite number.
    """
    text, where = _source_text(source)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{where}: not valid TOML: {exc}") from None
    parsed = _resolved(doc, where)
    for key, value in values.items():
        section, _, quantity = key.rpartition(".")
        if section not in _SECTIONS or quantity not in _SECTIONS[section]:
            known = ", ".join(f"{s}.{q}" for s in _SECTIONS for q in _SECTIONS[s])
            raise SpecError(f"unknown spec quantity {key!r} (known: {known})")
        if isinstance(value, bool) or not math.isfinite(float(value)):
            raise SpecError(f"{key} must be a finite number, got {value!r}")
        if quantity in ("noise_density", "noise_sigma"):
            parsed[section].pop("noise_density", None)
            parsed[section].pop("noise_sigma", None)
        parsed[section][quantity] = float(value)
    return _build(str(doc.get("name", Path(where).stem)), parsed, where)


def with_imu_rate(spec: SensorSpec, rate_hz: float) -> SensorSpec:
    """The same sensors sampled at another IMU rate (noise densities kept)."""
    return replace(spec, imu=replace(spec.imu, rate_hz=rate_hz))
