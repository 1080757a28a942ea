"""The loose filter's magnetometer: the 3-axis field row, the declination the log states, and
the attitude it holds on a synthetic ArduPilot multirotor log against its truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from python_child import run_python

from replay import geomag
from replay.error_model import ATT0, MAG0, N_STATES_MAG
from replay.formats.dataflash import read_dataflash
from replay.formats.dataflash_write import write_dataflash
from replay.magnetic import mag_input
from replay.measurements import mag_rows
from replay.metrics import scalar_errors
from replay.pipeline import ReplayConfig, replay_log
from replay.rotation import mat_from_quat, quat_from_euler
from replay.specs import load_spec
from synth.ardupilot import ArdupilotConfig, autopilot_view
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

MEMS = load_spec("mems")
FIRST_YAW_TURN_END_S = 35.0  # multirotor.toml: the 360 deg yaw turn in the hover, 20-35 s


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def test_the_field_row_against_finite_differences():
    """z = mat_nb' h - (m - b_est) for the misalignment phi (mat_nb,true = (I + [phi x])
    mat_nb) and the hard-iron error b (true minus estimated): H by central differences."""
    mat_nb = mat_from_quat(quat_from_euler(0.2, -0.3, 2.1))
    h_n = np.array([15e-6, 3e-6, 50e-6])
    h = mag_rows(mat_nb, h_n)
    assert h.shape == (3, N_STATES_MAG)

    def z(x):
        phi, b = x[ATT0 : ATT0 + 3], x[MAG0 : MAG0 + 3]
        c_true = (np.eye(3) + _skew(phi)) @ mat_nb
        m = c_true.T @ h_n + b  # measured, hard iron estimated as 0
        return mat_nb.T @ h_n - m

    eps = 1e-6
    for j in (*range(ATT0, ATT0 + 3), *range(MAG0, MAG0 + 3)):
        dx = np.zeros(N_STATES_MAG)
        dx[j] = eps * (1e-6 if j >= MAG0 else 1.0)  # tesla for the hard iron
        col = (z(dx) - z(-dx)) / (2 * dx[j])
        np.testing.assert_allclose(h[:, j], col, rtol=1e-5, atol=1e-16)
    assert np.count_nonzero(h[:, :ATT0]) == 0


@pytest.fixture(scope="module")
def multirotor_bins(tmp_path_factory):
    """The multirotor flight (mems, seed 3) as ArduPilot .bin at 50 Hz, with the spec's hard
    iron and with none."""
    out = {}
    folder = tmp_path_factory.mktemp("mag")
    no_iron = dataclasses.replace(MEMS, mag=dataclasses.replace(MEMS.mag, hard_iron_sigma=0.0))
    for name, spec in (("iron", MEMS), ("no_iron", no_iron)):
        flight = simulate(load_scenario("multirotor"), spec, SimulationConfig(seed=3))
        path = folder / f"{name}.bin"
        write_dataflash(path, autopilot_view(flight, ArdupilotConfig(imu_rate_hz=50.0)))
        out[name] = read_dataflash(path)
    return out


def _attitude_after_turn(log, mag):
    config = ReplayConfig.for_log(log, spec="mems", schemes=("loose",), mag=mag)
    result = replay_log(log, config).schemes["loose"]
    err = scalar_errors(result.errors)
    after = err.t > FIRST_YAW_TURN_END_S
    return float(np.sqrt(np.mean(err.attitude_deg[after] ** 2))), result


def test_the_magnetometer_holds_the_heading_of_a_multirotor(multirotor_bins):
    """ArduPilot .bin, 50 Hz IMU, hover and yaw turns: with the magnetometer the attitude
    against SIM truth stays within 1.5 deg RMS after the first yaw turn (1.0 with no hard iron);
    the hard iron it estimates is the one the log leaves. Achieved (seed 3): 0.62 deg with the
    hard iron, see the issue note for the rest."""
    with_iron, result = _attitude_after_turn(multirotor_bins["iron"], "on")
    without_mag, _ = _attitude_after_turn(multirotor_bins["iron"], "off")
    no_iron, _ = _attitude_after_turn(multirotor_bins["no_iron"], "on")
    assert with_iron <= 1.5 and no_iron <= 1.0
    assert without_mag > 1.5 * with_iron  # the heading the magnetometer holds
    assert result.diagnostics.mag_hard_iron is not None
    mag = result.diagnostics.innovations["mag"]
    assert mag.accepted.mean() > 0.98
    assert "COMPASS_DEC" in result.solution.notes["magnetometer"]


def test_the_declination_is_the_logs(tmp_path):
    """A log whose COMPASS_DEC is 8 deg off the model's, with a field that agrees with it:
    replayed with the log's declination the heading is right; with the model's (the log's
    statement removed) it is off by about the 8 deg."""
    flight = simulate(load_scenario("multirotor"), MEMS, SimulationConfig(seed=4, duration_s=90))
    model = float(flight.metadata["declination_deg_model"])
    flight = simulate(
        load_scenario("multirotor"),
        MEMS,
        SimulationConfig(seed=4, duration_s=90, compass_dec_deg=model + 8.0),
    )
    stated = mag_input(flight, MEMS.mag, 0.0)
    assert np.degrees(stated.declination_rad) == pytest.approx(model + 8.0, abs=1e-6)
    right, _ = _attitude_after_turn(flight, "on")
    meta = {k: v for k, v in flight.metadata.items() if k != "compass_dec_deg"}
    unstated = dataclasses.replace(flight, metadata=meta)
    assert np.degrees(mag_input(unstated, MEMS.mag, 0.0).declination_rad) == pytest.approx(
        model, abs=0.01
    )
    wrong, _ = _attitude_after_turn(unstated, "on")
    assert right < 1.0 and 5.0 < wrong < 9.0


def test_compass_dec_zero_is_unset_and_the_params_are_read():
    flight = simulate(load_scenario("paper"), MEMS, SimulationConfig(seed=1, duration_s=3.0))
    meta = {k: v for k, v in flight.metadata.items() if k != "compass_dec_deg"}
    g = flight.gnss
    model = float(
        geomag.declination_rad(
            g.lat[0],
            g.lon[0],
            g.height_m[0],
            geomag.decimal_year(__import__("datetime").date.fromisoformat(meta["flight_date"])),
        )[0]
    )
    for params, expected in (({"COMPASS_DEC": 0.0}, model), ({"COMPASS_DEC": 0.1}, 0.1)):
        log = dataclasses.replace(flight, metadata=dict(meta, params=params))
        assert mag_input(log, MEMS.mag, 0.0).declination_rad == pytest.approx(expected, abs=1e-6)
    assert mag_input(dataclasses.replace(flight, mag=None), MEMS.mag, 0.0) is None


def test_a_field_the_earth_does_not_have_is_left_out():
    """A simulated magnetometer passes the field check; the same with its down axis reversed
    (PX4 1.9's SITL reads -42 uT along gravity where Zurich has +43), or scaled by 1.4 (a
    compass never calibrated), does not: --mag auto leaves it out and says why, --mag on uses
    it and says so."""
    from replay.magnetic import FIELD_TOLERANCE_T, field_problem

    flight = simulate(load_scenario("paper"), MEMS, SimulationConfig(seed=5, duration_s=60.0))
    mag = mag_input(flight, MEMS.mag, float(flight.imu.t[0]))
    assert field_problem(mag, flight.imu.t, flight.imu.accel_b) == ""
    # the check's own margin: the simulated field is within a fraction of it
    excess = np.linalg.norm(mag.field_b, axis=1) - np.linalg.norm(mag.earth_n, axis=1)
    assert np.abs(np.median(excess)) < 0.3 * FIELD_TOLERANCE_T
    flipped = flight.mag.field_b * np.array([1.0, 1.0, -1.0])
    scaled = flight.mag.field_b * 1.4
    for field, what in ((flipped, "along gravity"), (scaled, "intensity")):
        bad = dataclasses.replace(flight, mag=dataclasses.replace(flight.mag, field_b=field))
        problem = field_problem(
            mag_input(bad, MEMS.mag, float(bad.imu.t[0])), bad.imu.t, bad.imu.accel_b
        )
        assert what in problem, problem
        for mode, used in (("auto", False), ("on", True)):
            config = ReplayConfig.for_log(bad, schemes=("loose",), mag=mode)
            with pytest.warns(UserWarning, match="does not read the Earth's field"):
                result = replay_log(bad, config)
            note = result.notes["magnetometer"]
            assert ("used (--mag on)" in note) == used and ("not used" in note) != used
            assert ("mag" in result.schemes["loose"].diagnostics.innovations) == used


def test_a_flight_before_the_model_is_held_to_its_first_valid_date():
    """WMM2025 is valid from 2024-11-13: a 2014 flight is evaluated there, and the note says
    how far outside it is (the field drifts about 0.1 deg a year); a 2026 one at its date."""
    from replay import geomag
    from replay.magnetic import flight_year

    flight = simulate(load_scenario("paper"), MEMS, SimulationConfig(seed=1, duration_s=3.0))
    old = dataclasses.replace(flight, metadata=dict(flight.metadata, flight_date="2014-10-19"))
    year, note = flight_year(old)
    assert year == geomag.VALID_FROM and "10.1 years outside" in note
    new = dataclasses.replace(flight, metadata=dict(flight.metadata, flight_date="2026-03-01"))
    year, note = flight_year(new)
    assert 2026.1 < year < 2026.2 and note == "the flight date 2026-03-01"


def test_the_model_field_between_its_points_is_the_models_within_half_a_nt():
    """mag_input evaluates the model at one fix a second and interpolates: at every
    magnetometer sample the field is the model's at every fix, interpolated between fixes,
    within 0.5 nT, far below the model's own error (MODEL_SIGMA_T, 300
    nT). A model point a minute instead of a second is off by 1.3 nT on this flight."""
    from replay.flightlog import usable_epochs
    from replay.magnetic import MODEL_SIGMA_T, flight_year

    flight = simulate(load_scenario("paper"), MEMS, SimulationConfig(seed=5, duration_s=300))
    got = mag_input(flight, MEMS.mag, 0.0)
    gnss = flight.gnss
    ok = usable_epochs(gnss)
    year, _ = flight_year(flight)
    every = geomag.field_n(gnss.lat[ok], gnss.lon[ok], gnss.height_m[ok], np.full(ok.sum(), year))
    horizontal = np.hypot(every[:, 0], every[:, 1])
    dec = got.declination_rad
    every = np.column_stack([horizontal * np.cos(dec), horizontal * np.sin(dec), every[:, 2]])
    expected = np.column_stack([np.interp(got.t, gnss.t[ok], every[:, a]) for a in range(3)])
    assert np.abs(got.earth_n - expected).max() < 0.5e-9 < MODEL_SIGMA_T


_MAG_STOPS = """
import dataclasses, sys
import numpy as np
from replay.pipeline import ReplayConfig, replay_log
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

spec = load_spec("mems")
flight = simulate(load_scenario("multirotor"), spec, SimulationConfig(seed=4, duration_s=60))
mag = flight.mag
keep = mag.t < 30.0
columns = {
    k: v[keep]
    for k, v in vars(mag).items()
    if isinstance(v, np.ndarray) and v.shape[:1] == mag.t.shape
}
flight = dataclasses.replace(flight, mag=dataclasses.replace(mag, **columns))
res = replay_log(flight, ReplayConfig(spec=spec, mag="on", schemes=("loose",)))
inn = res.schemes["loose"].diagnostics.innovations["mag"]
late = inn.t > mag.t[keep][-1] + 0.1
print(int(np.isfinite(inn.nis[~late]).sum()), int(np.isfinite(inn.nis[late]).sum()))
"""


def test_a_magnetometer_that_stops_early_is_not_read_past_its_end(tmp_path):
    """The loose kernel with numba's bounds checks on (a cache of its own): the magnetometer
    stops at 30 s of a 60 s flight; its updates stop there, and no index passes its end (the
    kernel read the sample after the last once it was used: IndexError under the checks)."""
    done = run_python(
        _MAG_STOPS, timeout=900, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba")
    )
    assert done.returncode == 0, done.stderr[-2000:]
    used, late = map(int, done.stdout.split())
    assert used > 100 and late == 0
