"""``inssynth``: write a simulated flight (VN-100 sensors by default) with truth as MCAP, tlog
(insreplay's own messages or the telemetry an ArduPilot vehicle streams), an ArduPilot
DataFlash ``.bin`` or a PX4 ULog ``.ulg``.

Exit codes: 0 written; 2 bad arguments, scenario or spec; 3 the output cannot be written.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from replay.flightlog import NavStream
from replay.formats.dataflash_write import write_dataflash
from replay.formats.mcap_log import write_mcap
from replay.formats.tlog import write_tlog, write_tlog_ardupilot
from replay.formats.ulog_write import Px4LogConfig, write_ulog_px4
from replay.specs import PRESETS, SpecError, load_spec, with_imu_rate
from synth.ardupilot import IMU_RATE_RANGE_HZ, ArdupilotConfig, _estimate, autopilot_view
from synth.faults import KINDS as FAULT_KINDS
from synth.faults import FaultError, apply_faults, parse_fault
from synth.scenario import BUILTIN, ScenarioError, load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, format_outages, parse_outages, simulate

EXIT_OK, EXIT_USAGE, EXIT_OUTPUT = 0, 2, 3
WRITERS = {".mcap": "mcap", ".tlog": "tlog", ".bin": "bin", ".ulg": "ulg"}
#: the truth rate by default: this, or the IMU rate when that is lower
TRUTH_RATE_HZ = 50.0
STREAM_RATE_HZ = 50.0
#: what the PX4 ULog holds (PX4's default logging profile)
PX4_LOG = Px4LogConfig()
#: what each preset spec is, for ``--help``
SPEC_LABELS = {
    "vn100": "the paper's VN-100, the default",
    "ideal": "noise-free, for checking algorithms",
    "mems": "a consumer-MEMS flight controller",
}


#: faults that change the IMU's sampling or the clock, not values
SAMPLING_FAULTS = ("imu-dropout", "imu-duplicate", "imu-reorder", "clock-jump")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    p = argparse.ArgumentParser(
        prog="inssynth",
        description="Simulate the IMU, baro and GNSS of a flight, with truth, at the rates of the "
        "sensor spec (vn100: 400, 100 and 10 Hz), and write it as MCAP (ROS 2 messages), a "
        "MAVLink 2 tlog, an ArduPilot DataFlash .bin or a PX4 ULog .ulg.",
        epilog="Example: inssynth -o paper_exp2.mcap --experiment 2 --seed 1",
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        type=Path,
        help="output file; the format follows the extension (.mcap, .tlog, .bin, .ulg) unless "
        "--format says it",
    )
    p.add_argument(
        "--format",
        choices=sorted(set(WRITERS.values())),
        default=None,
        help="mcap (ROS 2 messages), tlog (MAVLink 2), bin (ArduPilot DataFlash) or ulg (PX4 "
        "ULog: sensor_combined at the IMU rate, EKF2-like estimate, ground truth topics); it "
        "must agree with the extension (default: from the extension)",
    )
    p.add_argument(
        "--dialect",
        choices=("insreplay", "ardupilot"),
        default="insreplay",
        help="tlog messages: insreplay's own (HIGHRES_IMU, GPS_INPUT, SIM_STATE) or what an "
        "ArduPilot vehicle streams (RAW_IMU, GPS_RAW_INT, SIMSTATE) (default: insreplay)",
    )
    p.add_argument(
        "--stream-rate",
        type=float,
        default=None,
        metavar="HZ",
        help=f"rate of the streamed messages of --dialect ardupilot (default: {STREAM_RATE_HZ:g})",
    )
    p.add_argument(
        "--imu-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="IMU rate: the simulated rate for mcap, ulg and insreplay tlogs; for bin and "
        "ardupilot tlogs the logged rate (25 to 400 Hz, a divisor of the simulated rate: the "
        "spec's, or this when higher) of the 20 Hz low-passed samples (default: the spec's, at "
        "most 400)",
    )
    p.add_argument(
        "--ardupilot-layout",
        choices=("4.x", "3.x"),
        default="4.x",
        help="DataFlash layouts of ArduPilot 4.5, or of 3.4 / 3.6 (EKF1 instead of XKF1, no POS) "
        "(default: 4.x)",
    )
    p.add_argument(
        "--scenario",
        default="paper",
        help=f"built-in scenario ({', '.join(BUILTIN)}) or a scenario TOML file (default: paper)",
    )
    outages = p.add_mutually_exclusive_group()
    outages.add_argument(
        "--experiment",
        type=int,
        choices=sorted(EXPERIMENTS),
        help="the paper's experiment: 1 no outages, 2 GNSS outages at "
        + format_outages(EXPERIMENTS[2])
        + " s",
    )
    outages.add_argument(
        "--outages",
        default=None,
        help="GNSS outage windows START-END in s, comma separated, e.g. 22-55,64-95",
    )
    p.add_argument(
        "--imu",
        "--spec",
        dest="spec",
        default="vn100",
        help="sensor spec: "
        + "; ".join(f"{name} ({SPEC_LABELS[name]})" for name in PRESETS)
        + "; or a spec TOML file",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="flight length in s: shorter cuts the scenario, longer repeats its "
        "segment list from the state reached (default: the scenario's own)",
    )
    p.add_argument(
        "--truth-rate",
        type=float,
        default=None,
        help=f"truth output rate in Hz, a divisor of the IMU rate (default: {TRUTH_RATE_HZ:g}, "
        "or the IMU rate when lower)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@TIME[:SIZE[:DURATION]]",
        help="a sensor fault, repeatable, e.g. gnss-spike@60:100 or imu-dropout@80::0.5; kinds: "
        + ", ".join(FAULT_KINDS)
        + " (synth/faults.py gives each one's SIZE and DURATION and their defaults); drawn "
        "from the seed. The sampling faults (imu-dropout, -duplicate, -reorder, clock-jump) "
        "are for mcap and insreplay tlogs",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    return p


def _progress_bar(enabled: bool):
    """A callback drawing a progress bar on stderr, or None."""
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=100, desc="truth", unit="%", file=sys.stderr, leave=False)

    def update(fraction: float) -> None:
        bar.n = round(100 * fraction)
        bar.refresh()

    return update, bar


def _output_format(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The format to write: --format, which must agree with the extension, else the extension."""
    by_extension = WRITERS.get(args.output.suffix.lower())
    if args.format is None:
        if by_extension is None:
            parser.error(
                f"output {args.output} must end in .mcap, .tlog or .bin (or .ulg; or give --format)"
            )
        return by_extension
    if by_extension is not None and by_extension != args.format:
        parser.error(f"--format {args.format} does not match the extension of {args.output}")
    return args.format


def _rates(spec, ardupilot: bool, args) -> tuple[object, float, float | None]:
    """(spec to simulate with, truth rate, IMU log rate of the ArduPilot view or None).

    Raises ValueError when the rates do not fit together.
    """
    if args.imu_rate is not None and not args.imu_rate > 0:
        raise ValueError("--imu-rate must be > 0")
    log_rate = None
    if ardupilot:
        native = spec.imu.rate_hz
        if args.imu_rate is not None and args.imu_rate > native:
            spec, native = with_imu_rate(spec, args.imu_rate), args.imu_rate
        log_rate = args.imu_rate if args.imu_rate is not None else min(native, IMU_RATE_RANGE_HZ[1])
        lo, hi = IMU_RATE_RANGE_HZ
        if not lo <= log_rate <= hi:
            raise ValueError(f"--imu-rate {log_rate:g} Hz must be within {lo:g} to {hi:g} Hz")
        if native % log_rate > 1e-9:
            raise ValueError(f"--imu-rate {log_rate:g} must divide the simulated {native:g} Hz")
        imu_rate = log_rate
    else:
        if args.imu_rate is not None:
            spec = with_imu_rate(spec, args.imu_rate)
        imu_rate = spec.imu.rate_hz
    truth_rate = args.truth_rate if args.truth_rate is not None else min(TRUTH_RATE_HZ, imu_rate)
    if not truth_rate > 0 or spec.imu.rate_hz % truth_rate > 1e-9:
        raise ValueError(
            f"--truth-rate {truth_rate:g} must divide the IMU rate {spec.imu.rate_hz:g} Hz"
        )
    return spec, truth_rate, log_rate


def px4_estimate(log) -> tuple[NavStream, float]:
    """EKF2's estimate for a ULog, and when it aligns (s): made as the ArduPilot view makes
    XKF1's (:mod:`synth.ardupilot`: the truth plus its stated constant error, unaligned before
    ``align_s``), without the AHRS trim, which PX4 does not have."""
    truth = log.truth
    if truth.height_datum == "ellipsoid":
        undulation = float(log.metadata.get("geoid_undulation_m", 0.0))
        truth = replace(truth, height_m=truth.height_m - undulation, height_datum="msl")
    estimate, _, origin = _estimate(truth, ArdupilotConfig(trim_rad=(0.0, 0.0)))
    return estimate, float(origin[0])


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (130 on Ctrl-C)."""
    from replay.errors import interruptible
    from replay.gc_policy import batch_thresholds

    with batch_thresholds():
        return interruptible("inssynth", _main, argv)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    fmt = _output_format(parser, args)
    ardupilot = fmt == "bin" or (fmt == "tlog" and args.dialect == "ardupilot")
    if args.dialect == "ardupilot" and fmt != "tlog":
        parser.error("--dialect is for tlog output")
    if args.stream_rate is not None and not (fmt == "tlog" and args.dialect == "ardupilot"):
        parser.error("--stream-rate is for --format tlog --dialect ardupilot")
    stream_rate = STREAM_RATE_HZ if args.stream_rate is None else args.stream_rate
    if not stream_rate > 0:
        parser.error("--stream-rate must be > 0")
    if not args.output.parent.is_dir():
        parser.error(f"output folder {args.output.parent} does not exist")
    if args.duration is not None and not args.duration > 0:
        parser.error("--duration must be > 0")
    try:
        scenario = load_scenario(args.scenario)
        spec = load_spec(args.spec)
        if args.outages is not None:
            windows = parse_outages(args.outages)
        else:
            windows = EXPERIMENTS[args.experiment] if args.experiment else ()
        spec, truth_rate, log_rate = _rates(spec, ardupilot, args)
        config = SimulationConfig(
            seed=args.seed,
            outages=windows,
            duration_s=args.duration,
            truth_rate_hz=truth_rate,
            experiment=args.experiment,
        )
        faults = [parse_fault(text) for text in args.fault]
        sampling = [f.text() for f in faults if f.kind in SAMPLING_FAULTS]
        if sampling and (ardupilot or fmt == "ulg"):
            raise FaultError(
                f"--fault {', '.join(sampling)}: sampling faults are for mcap and insreplay "
                "tlogs, not for the ArduPilot outputs (their IMU is low-passed and resampled) "
                "or ULog (its vehicle_imu intervals)"
            )
    except (ScenarioError, SpecError, ValueError) as exc:
        print(f"inssynth: error: {exc}", file=sys.stderr)
        return EXIT_USAGE

    started = time.perf_counter()
    long_run = (args.duration or 0.0) > 600.0 and sys.stderr.isatty() and not args.quiet
    progress, bar = _progress_bar(long_run)
    try:
        log = simulate(scenario, spec, config, progress=progress)
        estimate = px4_estimate(log) if fmt == "ulg" else None  # EKF2's: not the faults'
        log = apply_faults(log, faults, args.seed, spec.imu)
        view = (
            autopilot_view(log, ArdupilotConfig(imu_rate_hz=log_rate, layout=args.ardupilot_layout))
            if ardupilot
            else None
        )
    except (ScenarioError, ValueError) as exc:
        print(f"inssynth: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        if bar is not None:
            bar.close()
    simulated = time.perf_counter()
    variances = {
        "gyro": spec.imu.gyro.noise_sigma(spec.imu.rate_hz) ** 2,
        "accel": spec.imu.accel.noise_sigma(spec.imu.rate_hz) ** 2,
        "baro_m2": spec.baro.noise_sigma_m**2,
    }
    try:
        if fmt == "mcap":
            n_messages = write_mcap(args.output, log, variances)
        elif fmt == "bin":
            n_messages = write_dataflash(args.output, view, layout=args.ardupilot_layout)
        elif fmt == "ulg":
            n_messages = write_ulog_px4(args.output, log, *estimate, PX4_LOG)
        elif view is not None:
            n_messages = write_tlog_ardupilot(args.output, view, stream_rate)
        else:
            n_messages = write_tlog(args.output, log)
    except OSError as exc:
        print(
            f"inssynth: error: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr
        )
        return EXIT_OUTPUT
    done = time.perf_counter()
    if not args.quiet:
        text = summary(args.output, log, n_messages, simulated - started, done - simulated)
        if view is not None:
            what = (
                f"ArduPilot {args.ardupilot_layout} DataFlash"
                if fmt == "bin"
                else f"ArduPilot telemetry streamed at {stream_rate:g} Hz"
            )
            imu_hz = (view.imu.t.size - 1) / (view.imu.t[-1] - view.imu.t[0])
            text += (
                f"\n  {what}: IMU logged at {imu_hz:g} Hz after a "
                f"{view.params['INS_GYRO_FILTER']:g} Hz low-pass"
            )
        elif estimate is not None:
            text += (
                f"\n  PX4 {PX4_LOG.version} ULog: sensor_combined at the IMU rate, fixes stamped "
                f"EKF2_GPS_DELAY = {PX4_LOG.gps_delay_ms:g} ms late, EKF2 aligned from "
                f"{estimate[1]:g} s"
            )
        if faults:
            text += "\n  faults: " + ", ".join(f.text() for f in faults)
        print(text)
    return EXIT_OK


def summary(path: Path, log, n_messages: int, t_sim: float, t_write: float) -> str:
    """A few lines on what was written."""
    lines = [f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {n_messages} messages)"]
    m = log.metadata
    lines.append(
        f"  scenario {m['scenario']}, spec {m['spec']}, seed {m['seed']}, "
        f"{float(m['duration_s']):g} s"
    )
    for name in ("imu", "baro", "gnss", "truth"):
        s = getattr(log, name)
        if s is not None and s.t.size > 1:
            rate = (s.t.size - 1) / (s.t[-1] - s.t[0])
            lines.append(f"  {name:5s} {s.t.size:8d} samples at {rate:g} Hz")
    outages = m["outages_s"] or "none"
    lines.append(f"  GNSS outages (no fix): {outages} s")
    lines.append(
        f"  simulated in {t_sim:.2f} s, written in {t_write:.2f} s "
        f"({n_messages / max(t_write, 1e-9):,.0f} messages/s)"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
