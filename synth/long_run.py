"""Numerical health of the loose filter over a long flight: ``python -m synth.long_run --hours 10``.

The paper's scenario is flown for hours (its segment list repeated) on the vn100 spec and
replayed by the loose filter with the smoother's nodes kept, which hold the filter's
posterior covariance ``P+`` at every epoch (packed upper triangles). Per hour of flight it
reports:

* whether every ``P+`` is finite and positive definite (a Cholesky factorisation of its
  correlation matrix at every epoch; ``P`` is symmetric by construction: ``replay.kalman``
  computes the upper triangle and mirrors it);
* the condition number of the correlation matrix ``D^-1/2 P D^-1/2`` (scale-free: ``P`` itself
  mixes m^2 and (rad/s)^2, a factor of 1e14 from its units alone) and its smallest eigenvalue;
* the sigmas of the constant-bias states, which have no process noise and shrink for as long
  as the flight excites them;
* the mean position NEES against the truth and the share of errors inside 3 sigma;
* whether anything in the solution is NaN or inf.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from replay import kalman
from replay.error_model import ACC_BIAS, GYRO_BIAS
from replay.loose import LooseOptions, LooseResult, run_loose
from replay.metrics import state_errors
from replay.specs import SensorSpec, load_spec
from synth.campaign import loose_start
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

FloatArray = NDArray[np.float64]
#: epochs unpacked at once (22 x 22 x 8 bytes each)
CHUNK = 20_000


@dataclass(frozen=True)
class Stretch:
    """The figures of one stretch of the flight (module docstring)."""

    from_h: float
    to_h: float
    epochs: int
    positive_definite: bool
    condition_max: float
    eigen_min: float
    accel_bias_sigma_ug: float
    gyro_bias_sigma_degph: float
    nees: float
    inside_3sigma: float
    finite: bool


def _health(p_packed: FloatArray, n: int) -> tuple[bool, FloatArray, FloatArray]:
    """(all positive definite, condition numbers, smallest eigenvalues) of the correlation
    matrices of packed covariances (k, n (n + 1) / 2)."""
    p = kalman.unpack_upper(p_packed, n)
    d = np.sqrt(np.einsum("kii->ki", p))
    ok = bool(np.isfinite(p).all() and (d > 0).all())
    if not ok:
        return False, np.full(p.shape[0], np.inf), np.full(p.shape[0], -np.inf)
    c = p / (d[:, :, None] * d[:, None, :])
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        ok = False
    eig = np.linalg.eigvalsh(c)
    return ok and bool((eig[:, 0] > 0).all()), eig[:, -1] / eig[:, 0], eig[:, 0]


def replay_long(hours: float, seed: int = 1, spec: SensorSpec | None = None) -> tuple:
    """The long flight and the loose filter's run on it (nodes kept)."""
    spec = spec or load_spec("vn100")
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=seed, duration_s=hours * 3600.0, truth_rate_hz=10.0),
    )
    start, init = loose_start(flight, spec, "baro", np.random.default_rng([seed, 7]))
    undulation = float(flight.metadata["geoid_undulation_m"])
    result = run_loose(
        flight,
        start,
        spec,
        init,
        LooseOptions(height_source="baro"),
        baro_offset_m=undulation,
        store_smoother=True,
    )
    return flight, result


def health(flight, result: LooseResult, stretch_h: float = 1.0) -> list[Stretch]:
    """The figures per ``stretch_h`` of flight (module docstring)."""
    nodes = result.diagnostics.smoother
    n = result.diagnostics.smoother.x_plus.shape[1]
    sol = result.solution
    err = state_errors(sol.nav, flight.truth)
    sigma = sol.sigma_position_n
    t_end = float(nodes.t[-1])
    out = []
    for k in range(max(1, math.ceil(t_end / (stretch_h * 3600.0) - 1e-9))):
        a, b = k * stretch_h * 3600.0, min(t_end, (k + 1) * stretch_h * 3600.0)
        rows = np.flatnonzero((nodes.t >= a) & (nodes.t <= b))
        ok, cond, eig = True, [], []
        for i in range(0, rows.size, CHUNK):
            good, c, e = _health(nodes.p_plus[rows[i : i + CHUNK]], n)
            ok &= good
            cond.append(c)
            eig.append(e)
        last = kalman.unpack_upper(nodes.p_plus[rows[-1] : rows[-1] + 1], n)[0]
        sel = (sol.nav.t >= a) & (sol.nav.t <= b)
        e, s = err.position_n[sel], sigma[sel]
        good = np.all(np.isfinite(e) & np.isfinite(s) & (s > 0), axis=1)
        z = e[good] / s[good]
        finite = all(
            np.isfinite(x[sel]).all()
            for x in (sol.nav.lat, sol.nav.lon, sol.nav.height_m, sol.nav.velocity_n)
        ) and bool(np.isfinite(sigma[sel]).all())
        out.append(
            Stretch(
                from_h=a / 3600.0,
                to_h=b / 3600.0,
                epochs=int(rows.size),
                positive_definite=ok,
                condition_max=float(np.max(np.concatenate(cond))),
                eigen_min=float(np.min(np.concatenate(eig))),
                accel_bias_sigma_ug=float(np.sqrt(np.max(np.diag(last)[ACC_BIAS])) / 9.80665 * 1e6),
                gyro_bias_sigma_degph=float(
                    np.degrees(np.sqrt(np.max(np.diag(last)[GYRO_BIAS]))) * 3600.0
                ),
                nees=float(np.mean(np.sum(z**2, axis=1))),
                inside_3sigma=float(np.mean(np.abs(z) < 3.0)),
                finite=finite,
            )
        )
    return out


def format_table(rows: list[Stretch]) -> str:
    lines = [
        "| hours | epochs | P+ positive definite | cond(corr P+) max | min eigenvalue | "
        "accel bias sigma ug | gyro bias sigma deg/h | position NEES | inside 3 sigma | finite |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.from_h:g}-{r.to_h:g} | {r.epochs} | {'yes' if r.positive_definite else 'NO'} "
            f"| {r.condition_max:.3g} | {r.eigen_min:.3g} | {r.accel_bias_sigma_ug:.3g} "
            f"| {r.gyro_bias_sigma_degph:.3g} | {r.nees:.2f} | {100 * r.inside_3sigma:.1f} % "
            f"| {'yes' if r.finite else 'NO'} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m synth.long_run", description=__doc__.splitlines()[0]
    )
    p.add_argument("--hours", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    started = time.perf_counter()
    flight, result = replay_long(args.hours, args.seed)
    replayed = time.perf_counter()
    rows = health(flight, result)
    if args.json:
        import json

        print(json.dumps([asdict(r) for r in rows], indent=1))
    else:
        print(
            f"paper scenario repeated for {args.hours:g} h, vn100, seed {args.seed}: simulated "
            f"and filtered in {replayed - started:.0f} s, checked in "
            f"{time.perf_counter() - replayed:.0f} s\n"
        )
        print(format_table(rows))
    bad = [r for r in rows if not (r.positive_definite and r.finite)]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
