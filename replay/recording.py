"""The rerun recording of one replay: ``write_recording(result, log, path, recording_id)``.

Everything goes in with ``send_columns`` (one call per series, not one per sample) on one
timeline, ``time`` (the log's clock, seconds as a duration). No wall clock is written and the
recording id is given by the caller (derived from the log), so two recordings of the same replay
hold the same content. The blueprint is in the same file, so ``rerun out.rrd`` opens on the
layout. Entity paths:

``/map/gnss``, ``/map/<scheme>``, ``/map/reference``
    GNSS fixes and tracks, latitude/longitude (the map view).
``/world/...``
    The same tracks in local NED metres about the first fix (the 3D view; the viewer is told
    the axes are forward-right-down, i.e. x north, y east, z down).
``/height/<source>``
    Heights (m, on the replay's datum) from baro, GNSS, the reference and each scheme.
``/<scheme>/error/{north,east,down,height,horizontal}``, ``/<scheme>/error/velocity/{n,e,d}``,
``/<scheme>/error/attitude/{n,e,d}``
    Errors against the reference (m, m/s, deg); each with ``.../plus3sigma`` and
    ``.../minus3sigma`` children from the scheme's own sigma where it has one.
``/<scheme>/sensor/{accel_bias,accel_drift,gyro_bias,gyro_drift}/{x,y,z}``, ``.../baro_error``
    The loose filter's sensor error estimates (m/s^2, deg/h, m) with +-3 sigma, beside
    ``/truth/sensor/...`` when the log has the true values (the paper's Fig. 5).
``/loose/innovation/<kind>/...``, ``/loose/nis/<kind>``, ``/loose/rejected/<kind>``
    Innovations, NIS and the epochs the gate rejected (as points on the NIS).
``/events``
    GNSS gaps (outages and no-fix spans), resets, the start: a text log; ``/gnss/fix`` the
    receiver's fix type.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay import earth, heights
from replay.error_model import SE_ACC_BIAS, SE_ACC_DRIFT, SE_BARO, SE_GYRO_BIAS, SE_GYRO_DRIFT
from replay.flightlog import FIX_3D, FlightLog, NavStream
from replay.formats.atomic import atomic_path
from replay.pipeline import ReplayResult, SchemeResult

FloatArray = NDArray[np.float64]
APP_ID = "insreplay"
TIMELINE = "time"
DEG_PER_H = 180.0 / np.pi * 3600.0
COLORS = {
    "loose": (31, 119, 220),
    "loose_smoothed": (20, 170, 90),
    "separate": (240, 130, 20),
    "reference": (40, 40, 40),
    "truth": (40, 40, 40),
    "gnss": (220, 40, 60),
    "baro": (150, 80, 200),
}
AXIS_COLORS = ((220, 50, 50), (40, 160, 60), (50, 80, 220))
MAX_PLOT_HZ = 50.0  #: time series are decimated to at most this rate


def recording_id(log_path: str | os.PathLike[str], settings: str) -> str:
    """A recording id derived from the log's content and the replay settings (a UUID string):
    the same log replayed the same way gives the same id."""
    h = hashlib.sha256()
    with open(log_path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    h.update(settings.encode())
    return str(uuid.UUID(h.hexdigest()[:32]))


def _duration(t: FloatArray) -> NDArray[np.timedelta64]:
    """Seconds as timedelta64[ns], rounded (a float conversion would truncate)."""
    return np.round(np.asarray(t, float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


class _Writer:
    """send_columns helpers bound to one recording."""

    def __init__(self, rec: Any) -> None:  # a rerun.RecordingStream
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.paths: list[str] = []

    def scalar(
        self,
        path: str,
        t: FloatArray,
        values: FloatArray,
        name: str,
        color: tuple[int, int, int],
        width: float = 1.5,
        points: bool = False,
    ) -> None:
        """One scalar series (non-finite samples left out) with its static style."""
        rr = self.rr
        values = np.asarray(values, float)
        ok = np.isfinite(values)
        if not ok.any():
            return
        if ok.sum() > 2:  # plotted at most at MAX_PLOT_HZ: a 400 Hz series adds nothing to see
            step = max(1, round(1.0 / (MAX_PLOT_HZ * float(np.median(np.diff(t))))))
            if step > 1:
                keep = np.zeros(t.size, bool)
                keep[::step] = True
                ok &= keep
        style = (
            rr.SeriesPoints(colors=[color], names=name, markers="circle", marker_sizes=3.0)
            if points
            else rr.SeriesLines(colors=[color], names=name, widths=width)
        )
        self.rec.log(path, style, static=True)
        self.rec.send_columns(
            path,
            indexes=[rr.TimeColumn(TIMELINE, duration=_duration(t[ok]))],
            columns=rr.Scalars.columns(scalars=values[ok]),
        )
        self.paths.append(path)

    def bounded(
        self,
        path: str,
        t: FloatArray,
        values: FloatArray,
        sigma: FloatArray | None,
        name: str,
        color: tuple[int, int, int],
    ) -> None:
        """A series and, given a sigma, its +-3 sigma bounds as children."""
        self.scalar(path, t, values, name, color)
        if sigma is not None:
            light = tuple(int(c + 0.55 * (255 - c)) for c in color)
            self.scalar(f"{path}/plus3sigma", t, 3.0 * sigma, f"{name} +3σ", light, 1.0)
            self.scalar(f"{path}/minus3sigma", t, -3.0 * sigma, f"{name} -3σ", light, 1.0)


def _local_ned(nav: NavStream, origin: tuple[float, float, float]) -> FloatArray:
    """Positions (n, 3) in metres north, east, down of ``origin`` (lat, lon rad, height m)."""
    return earth.geodetic_to_ned(nav.lat, nav.lon, nav.height_m, origin)


def _tracks(w: _Writer, result: ReplayResult, log: FlightLog) -> None:
    rr, rec = w.rr, w.rec
    g = log.gnss
    fix = (g.fix >= FIX_3D) & np.isfinite(g.lat) & np.isfinite(g.lon)
    first = int(np.argmax(fix))
    g_height = g.height_m + result.gnss_height_offset_m
    origin = (float(g.lat[first]), float(g.lon[first]), float(g_height[first]))
    rec.log("/world", rr.ViewCoordinates.FRD, static=True)  # x north, y east, z down
    latlon = np.degrees(np.column_stack([g.lat[fix], g.lon[fix]]))
    rec.log(
        "/map/gnss",
        rr.GeoPoints(lat_lon=latlon, radii=rr.Radius.ui_points(2.5), colors=[COLORS["gnss"]]),
        static=True,
    )
    gnss_nav = NavStream(
        t=g.t[fix],
        lat=g.lat[fix],
        lon=g.lon[fix],
        height_m=g_height[fix],
        velocity_n=np.zeros((int(fix.sum()), 3)),
        quat_nb=np.tile([1.0, 0.0, 0.0, 0.0], (int(fix.sum()), 1)),
    )
    rec.log(
        "/world/gnss",
        rr.Points3D(_local_ned(gnss_nav, origin), colors=[COLORS["gnss"]], radii=0.6),
        static=True,
    )
    navs = {"reference": result.reference.nav}
    navs |= {key: s.solution.nav for key, s in result.schemes.items()}
    for key, nav in navs.items():
        ok = np.isfinite(nav.lat) & np.isfinite(nav.lon)
        if ok.sum() < 2:
            continue
        step = max(1, int(ok.sum()) // 20000)  # a track line needs no more points than that
        pts = np.degrees(np.column_stack([nav.lat[ok], nav.lon[ok]]))[::step]
        color = COLORS.get(key, COLORS["reference"])
        rec.log(
            f"/map/{key}",
            rr.GeoLineStrings(lat_lon=[pts], radii=rr.Radius.ui_points(1.5), colors=[color]),
            static=True,
        )
        ned = _local_ned(nav.rows(ok), origin)
        ned = ned[np.all(np.isfinite(ned), axis=1)][::step]
        rec.log(f"/world/{key}", rr.LineStrips3D([ned], colors=[color], radii=0.3), static=True)
        if key in result.schemes:
            t = nav.t[ok]
            rec.send_columns(
                f"/world/{key}/position",
                indexes=[rr.TimeColumn(TIMELINE, duration=_duration(t[::step]))],
                columns=rr.Points3D.columns(positions=ned, radii=np.full(len(ned), 1.5)),
            )


def _heights(w: _Writer, result: ReplayResult, log: FlightLog) -> None:
    g = log.gnss
    fix = g.fix >= FIX_3D
    w.scalar(
        "/height/gnss",
        g.t[fix],
        g.height_m[fix] + result.gnss_height_offset_m,
        "GNSS",
        COLORS["gnss"],
        points=True,
    )
    if log.baro is not None and result.baro_offset_m is not None:
        h, _ = heights.baro_altitudes(log.baro)
        w.scalar("/height/baro", log.baro.t, h + result.baro_offset_m, "baro", COLORS["baro"], 1.0)
    ref = result.reference.nav
    w.scalar("/height/reference", ref.t, ref.height_m, result.reference.kind, COLORS["truth"])
    for key, s in result.schemes.items():
        nav = s.solution.nav
        w.scalar(f"/height/{key}", nav.t, nav.height_m, s.name, COLORS.get(key, (0, 0, 0)))


def _errors(w: _Writer, key: str, s: SchemeResult) -> None:
    t, e = s.errors.t, s.errors
    color = COLORS.get(key, (0, 0, 0))
    sp, sv = s.solution.sigma_position_n, s.solution.sigma_velocity_n
    for i, axis in enumerate(("north", "east", "down")):
        w.bounded(
            f"/{key}/error/{axis}", t, e.position_n[:, i], sp[:, i], f"{axis} m", AXIS_COLORS[i]
        )
    w.bounded(f"/{key}/error/height", t, -e.position_n[:, 2], sp[:, 2], f"{s.name} height", color)
    w.scalar(
        f"/{key}/error/horizontal",
        t,
        np.hypot(e.position_n[:, 0], e.position_n[:, 1]),
        s.name,
        color,
    )
    for i, axis in enumerate("ned"):
        w.bounded(
            f"/{key}/error/velocity/{axis}",
            t,
            e.velocity_n[:, i],
            sv[:, i],
            f"v{axis} m/s",
            AXIS_COLORS[i],
        )
        sa = np.degrees(s.sigma_attitude_n[:, i]) if s.sigma_attitude_n is not None else None
        w.bounded(
            f"/{key}/error/attitude/{axis}",
            t,
            np.degrees(e.misalignment_n[:, i]),
            sa,
            f"misalignment {axis} deg",
            AXIS_COLORS[i],
        )


#: (group, slice into the sensor error columns, scale to the plotted unit, unit)
_SENSOR_GROUPS = (
    ("accel_bias", SE_ACC_BIAS, 1.0, "m/s²"),
    ("accel_drift", SE_ACC_DRIFT, 1.0, "m/s²"),
    ("gyro_bias", SE_GYRO_BIAS, DEG_PER_H, "deg/h"),
    ("gyro_drift", SE_GYRO_DRIFT, DEG_PER_H, "deg/h"),
)


def _sensors(w: _Writer, key: str, s: SchemeResult) -> None:
    if s.sensor_errors is None:
        return
    t = s.solution.nav.t
    for group, cols, scale, unit in _SENSOR_GROUPS:
        for i, axis in enumerate("xyz"):
            c = cols.start + i
            w.bounded(
                f"/{key}/sensor/{group}/{axis}",
                t,
                scale * s.sensor_errors[:, c],
                scale * s.sigma_sensor_errors[:, c],
                f"{group} {axis} {unit}",
                AXIS_COLORS[i],
            )
    w.bounded(
        f"/{key}/sensor/baro_error",
        t,
        s.sensor_errors[:, SE_BARO],
        s.sigma_sensor_errors[:, SE_BARO],
        "baro error m",
        COLORS["baro"],
    )


def _sensor_truth(w: _Writer, log: FlightLog) -> None:
    se = log.sensor_errors
    if se is None:
        return
    step = max(1, se.t.size // 20000)
    t = se.t[::step]
    for group, _, scale, unit in _SENSOR_GROUPS:
        values = getattr(se, f"{group}_b")[::step]
        for i, axis in enumerate("xyz"):
            w.scalar(
                f"/truth/sensor/{group}/{axis}",
                t,
                scale * values[:, i],
                f"true {group} {axis} {unit}",
                (0, 0, 0),
                1.0,
            )
    w.scalar(
        "/truth/sensor/baro_error",
        t,
        se.baro_dynamic_error_m[::step],
        "true baro error m",
        (0, 0, 0),
    )


_INNOVATION_AXES = {
    "baro": ("height",),
    "gnss_position": ("north", "east", "down"),
    "gnss_velocity": ("north", "east", "down"),
    "mag": ("x_uT", "y_uT", "z_uT"),  # body axes, shown in microtesla
}
#: what a kind's innovations are multiplied by in the recording (the magnetometer's T to uT)
_INNOVATION_SCALE = {"mag": 1e6}


def _innovations(w: _Writer, key: str, s: SchemeResult) -> None:
    d = s.diagnostics
    if d is None:
        return
    for kind, inn in d.innovations.items():
        scale = _INNOVATION_SCALE.get(kind, 1.0)
        for i in range(inn.innovation.shape[1]):
            axis = _INNOVATION_AXES[kind][i]
            w.bounded(
                f"/{key}/innovation/{kind}/{axis}",
                inn.t,
                scale * inn.innovation[:, i],
                scale * np.sqrt(inn.s_diag[:, i]),
                f"{kind} {axis}",
                AXIS_COLORS[i % 3],
            )
        w.scalar(f"/{key}/nis/{kind}", inn.t, inn.nis, f"NIS {kind}", COLORS.get(key, (0, 0, 0)))
        rejected = ~inn.accepted
        if rejected.any():
            w.scalar(
                f"/{key}/rejected/{kind}",
                inn.t[rejected],
                inn.nis[rejected],
                f"rejected {kind}",
                (220, 0, 0),
                points=True,
            )


def _events(w: _Writer, result: ReplayResult, log: FlightLog) -> None:
    rr = w.rr
    times, texts, levels = [result.start_t], [f"start ({result.init.method})"], ["INFO"]
    for a, b in result.gnss_gaps:
        times += [a, b]
        texts += [f"GNSS gap begins ({b - a:.1f} s without a fix)", "GNSS fix again"]
        levels += ["WARN", "INFO"]
    order = np.argsort(times, kind="stable")
    w.rec.send_columns(
        "/events",
        indexes=[rr.TimeColumn(TIMELINE, duration=_duration(np.asarray(times)[order]))],
        columns=rr.TextLog.columns(
            text=[texts[i] for i in order], level=[levels[i] for i in order]
        ),
    )
    g = log.gnss
    w.scalar("/gnss/fix", g.t, g.fix.astype(float), "fix type", COLORS["gnss"], 1.0)


def _map_zoom(result: ReplayResult) -> float:
    """A web-map zoom level that frames the reference track in about 200 px (256-px tiles)."""
    nav = result.reference.nav
    ok = np.isfinite(nav.lat) & np.isfinite(nav.lon)
    if ok.sum() < 2:
        return 16.0
    lat = nav.lat[ok]
    span_m = max(
        float(np.ptp(lat)) * earth.A,
        float(np.ptp(nav.lon[ok])) * earth.A * float(np.cos(np.mean(lat))),
        50.0,
    )
    metres_per_px_at_zoom0 = 2 * np.pi * earth.A * float(np.cos(np.mean(lat))) / 256.0
    return float(np.clip(np.log2(metres_per_px_at_zoom0 * 200.0 / span_m), 1.0, 19.0))


def blueprint(result: ReplayResult) -> Any:  # rerun.blueprint.Blueprint
    """The layout: an overview (map, heights, errors), per-scheme error grids, the sensor
    estimates, the innovations, and the 3D tracks."""
    import rerun as rr
    import rerun.blueprint as rrb

    full = rrb.TimeAxis(
        view_range=rr.TimeRange(
            start=rr.TimeRangeBoundary.infinite(), end=rr.TimeRangeBoundary.infinite()
        )
    )
    keys = list(result.schemes)

    def series(name: str, contents: list[str]) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin="/", contents=contents, name=name, axis_x=full)

    main = "loose" if "loose" in keys else keys[0]
    # the overview's height error: the filter (and smoother) with its bounds; the separate
    # scheme's metre-level noise would hide them (it has its own tab, and is in the table)
    filtered = [k for k in keys if k.startswith("loose")] or [main]
    overview = rrb.Grid(
        rrb.MapView(origin="/map", name="Map: GNSS fixes and tracks", zoom=_map_zoom(result)),
        series("Height (m)", ["/height/**"]),
        series(
            f"Height error (m): {' and '.join(filtered)}, ±3σ",
            [f"/{k}/error/height" for k in filtered] + [f"/{main}/error/height/**"],
        ),
        series("Horizontal error (m)", [f"/{k}/error/horizontal" for k in keys]),
        rrb.TextLogView(origin="/events", name="Events"),
        series("GNSS fix type", ["/gnss/fix"]),
        grid_columns=2,
        name="Overview",
    )
    tabs = [overview]
    for k in keys:
        views = [
            series(f"{k}: {a} error (m), ±3σ", [f"/{k}/error/{a}/**"])
            for a in ("north", "east", "down")
        ]
        views += [
            series(f"{k}: velocity {a} error (m/s), ±3σ", [f"/{k}/error/velocity/{a}/**"])
            for a in "ned"
        ]
        views += [
            series(f"{k}: misalignment {a} (deg), ±3σ", [f"/{k}/error/attitude/{a}/**"])
            for a in "ned"
        ]
        tabs.append(rrb.Grid(*views, grid_columns=3, name=f"Errors: {k}"))
    if result.schemes.get(main) is not None and result.schemes[main].sensor_errors is not None:
        views = []
        for group, _, _, unit in _SENSOR_GROUPS:
            for axis in "xyz":
                views.append(
                    series(
                        f"{group} {axis} ({unit})",
                        [f"/{main}/sensor/{group}/{axis}/**", f"/truth/sensor/{group}/{axis}"],
                    )
                )
        views.append(
            series("baro error (m)", [f"/{main}/sensor/baro_error/**", "/truth/sensor/baro_error"])
        )
        tabs.append(rrb.Grid(*views, grid_columns=3, name="Sensor errors"))
        tabs.append(
            rrb.Grid(
                series("NIS and rejections", [f"/{main}/nis/**", f"/{main}/rejected/**"]),
                series("baro innovation (m), ±σ", [f"/{main}/innovation/baro/**"]),
                series("GNSS position innovation (m)", [f"/{main}/innovation/gnss_position/**"]),
                series("GNSS velocity innovation (m/s)", [f"/{main}/innovation/gnss_velocity/**"]),
                grid_columns=2,
                name="Innovations",
            )
        )
    tabs.append(
        rrb.Spatial3DView(
            origin="/world",
            name="3D tracks (NED)",
            time_ranges=rr.VisibleTimeRange(
                TIMELINE,
                start=rr.TimeRangeBoundary.infinite(),
                end=rr.TimeRangeBoundary.cursor_relative(),
            ),
        )
    )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def write_recording(
    result: ReplayResult,
    log: FlightLog,
    path: str | os.PathLike[str],
    recording_id: str,
) -> list[str]:
    """Write the recording of ``result`` to ``path`` (atomically); returns the entity paths of
    the time series written."""
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    w = _Writer(rec)
    with atomic_path(path) as tmp:
        rec.save(str(tmp))
        rec.send_blueprint(blueprint(result), make_active=True, make_default=True)
        rec.send_recording_name(Path(result.log).name or "insreplay")
        try:
            _tracks(w, result, log)
            _heights(w, result, log)
            for key, s in result.schemes.items():
                _errors(w, key, s)
                _sensors(w, key, s)
                _innovations(w, key, s)
            _sensor_truth(w, log)
            _events(w, result, log)
        finally:
            rec.flush()
            rec.disconnect()
    return w.paths
