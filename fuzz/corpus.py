"""The seed logs the fuzzer mutates: small synthetic logs of every format and variant.

All are made here from the simulator, deterministically (fixed seeds), and cached by the
project version in a folder: never copies of real logs.

========== ==========================================================================
reader     seeds
========== ==========================================================================
dataflash  ArduPilot 4.x and 3.x layouts, 12 s (at 100 Hz IMU, to stay small)
tlog       insreplay's own messages (4 s) and an ArduPilot vehicle's stream (12 s)
mcap       zstd chunks with CRCs (as written, 4 s) and the same messages uncompressed
           with CRCs off (so mutations reach the CDR decoder, not only the CRC check)
ulog       PX4 1.15 and 1.14 field layouts, 12 s
========== ==========================================================================
"""

from __future__ import annotations

import os
from pathlib import Path

from replay import __version__

READERS = ("dataflash", "tlog", "mcap", "ulog")
#: shortest flight the ArduPilot and PX4 views accept (their EKF aligns at 10 s), s
_ALIGNED_S = 12.0


def cache_folder() -> Path:
    """``$INSREPLAY_FUZZ_CACHE``, else ``~/.cache/insreplay-fuzz/<version>``."""
    env = os.environ.get("INSREPLAY_FUZZ_CACHE")
    base = Path(env) if env else Path.home() / ".cache" / "insreplay-fuzz"
    return base / __version__


def _synth(path: Path, *args: str) -> None:
    from synth.cli import main as inssynth

    code = inssynth(["-o", str(path), "--seed", "3", "-q", *args])
    if code != 0:
        raise RuntimeError(f"inssynth {' '.join(args)} -> {path}: exit {code}")


def _mcap_plain(source: Path, path: Path) -> None:
    """``source`` rewritten with uncompressed chunks and no CRCs (mcap's own reader and
    writer)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from replay.formats.atomic import atomic_output

    with open(source, "rb") as f, atomic_output(path) as out:
        reader = make_reader(f)
        writer = Writer(
            out, compression=CompressionType.NONE, enable_crcs=False, chunk_size=64 * 1024
        )
        writer.start(profile="ros2", library="insreplay fuzz corpus")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        writer.finish()


def _ulog_114(path: Path) -> None:
    from replay.formats.ulog_write import Px4LogConfig, write_ulog_px4
    from replay.specs import load_spec
    from synth.cli import px4_estimate
    from synth.scenario import load_scenario
    from synth.simulate import SimulationConfig, simulate

    flight = simulate(
        load_scenario("paper"), load_spec("vn100"), SimulationConfig(seed=3, duration_s=12.0)
    )
    write_ulog_px4(path, flight, *px4_estimate(flight), Px4LogConfig(version="1.14"))


def _make(name: str, path: Path) -> None:
    d = str(_ALIGNED_S)
    makers = {
        "ardupilot4x.bin": lambda: _synth(path, "--duration", d, "--imu-rate", "100"),
        "ardupilot3x.bin": lambda: _synth(
            path, "--duration", d, "--imu-rate", "100", "--ardupilot-layout", "3.x"
        ),
        "insreplay.tlog": lambda: _synth(path, "--duration", "4"),
        "ardupilot.tlog": lambda: _synth(path, "--duration", d, "--dialect", "ardupilot"),
        "zstd.mcap": lambda: _synth(path, "--duration", "4"),
        "plain.mcap": lambda: _mcap_plain(seed_path("zstd.mcap"), path),
        "px4_115.ulg": lambda: _synth(path, "--duration", d),
        "px4_114.ulg": lambda: _ulog_114(path),
    }
    makers[name]()


SEEDS: dict[str, tuple[str, ...]] = {
    "dataflash": ("ardupilot4x.bin", "ardupilot3x.bin"),
    "tlog": ("insreplay.tlog", "ardupilot.tlog"),
    "mcap": ("zstd.mcap", "plain.mcap"),
    "ulog": ("px4_115.ulg", "px4_114.ulg"),
}


def seed_path(name: str) -> Path:
    """The seed log ``name``, made first if it is not in the cache."""
    folder = cache_folder()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    if not path.exists():
        _make(name, path)
    return path


def seeds(reader: str) -> dict[str, bytes]:
    """The seed logs of ``reader``, by name."""
    return {name: seed_path(name).read_bytes() for name in SEEDS[reader]}
