"""Acceleration-limited time-optimal bound of a stroke with toppra (composable path constraints).

The path is the stroke's [ψ, θ, α, β](s) on a cubic spline (``toppra.SplineInterpolator``);
constraints: ``JointVelocityConstraint`` (gimbal limits for ψ, θ; the exercise's joint speed cap for
α, β) and ``JointAccelerationConstraint`` (gimbal limits; α, β unconstrained). TOPP-RA's profile
is the time-optimal *acceleration*-limited one: a lower bound for the jerk-limited plan (ratio ≥ 1
up to toppra's discretisation), and the initial guess of the OCP.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ankle_ocp.errors import SolverFailure
from ankle_ocp.limits import RigLimits
from trajectories.paths import PathFit

logging.getLogger("toppra").setLevel(logging.ERROR)

_BIG = 1e6


@dataclass
class ToppraProfile:
    """Path velocity ṡ on a grid of s (rest at both ends) and the resulting duration."""

    s: np.ndarray
    sd: np.ndarray
    t: np.ndarray  #: time at each grid point
    duration: float

    def at_times(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, ṡ) at the given times (linear in between grid points)."""
        times = np.clip(times, 0.0, self.duration)
        return np.interp(times, self.t, self.s), np.interp(times, self.t, self.sd)


def toppra_profile(fit: PathFit, limits: RigLimits, speed_cap_dps: float, n_grid: int = 200,
                   end_range=None) -> ToppraProfile:
    """TOPP-RA rest-to-rest profile of the fitted path under velocity and acceleration limits
    (``end_range`` = (EndRange, joint bounds): α, β slower toward their ROM's ends, as in the OCP)."""
    import toppra  # local import: toppra loads matplotlib (~0.9 s), which every command would pay at start
    import toppra.algorithm as talgo  # local import: toppra, as above
    import toppra.constraint as tcon  # local import: toppra, as above

    ss = np.linspace(0.0, 1.0, 101)
    way = fit.eval(ss)
    path = toppra.SplineInterpolator(ss, way)
    vlim = np.array([limits.vmax[0], limits.vmax[1], speed_cap_dps, speed_cap_dps])
    alim = np.array([limits.amax[0], limits.amax[1], _BIG, _BIG])
    if end_range is None:
        velocity = tcon.JointVelocityConstraint(np.column_stack([-vlim, vlim]))
    else:
        er, bounds = end_range
        lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])

        def vlim_at(s: float) -> np.ndarray:
            q = fit.eval(np.array([s]))[0, 2:]
            out = np.column_stack([-vlim, vlim])
            out[2:, 0] = -np.minimum(speed_cap_dps, er.cap_dps(q - lo))
            out[2:, 1] = np.minimum(speed_cap_dps, er.cap_dps(hi - q))
            return out

        velocity = tcon.JointVelocityConstraintVarying(vlim_at)
    constraints = [
        velocity,
        tcon.JointAccelerationConstraint(np.column_stack([-alim, alim]),
                                         discretization_scheme=tcon.DiscretizationType.Interpolation),
    ]
    grid = np.linspace(0.0, 1.0, n_grid + 1)
    inst = talgo.TOPPRA(constraints, path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    inst.compute_parameterization(0.0, 0.0)
    data = inst.problem_data
    if data.return_code != talgo.ParameterizationReturnCode.Ok or data.sd_vec is None:
        raise SolverFailure(f"toppra could not parameterise the stroke (return code {data.return_code})")
    sd = np.maximum(np.asarray(data.sd_vec, dtype=float), 0.0)
    ds = np.diff(grid)
    dt = 2 * ds / np.maximum(sd[:-1] + sd[1:], 1e-12)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return ToppraProfile(grid, sd, t, float(t[-1]))
