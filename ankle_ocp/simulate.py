"""Simulated acquisition: a hidden patient on the digital twin, read through the rig's encoders.

:func:`simulate_session` is what ``ankle-ocp simulate`` and the tests use to make session data
with known truth: it solves the closed chain at each pattern pose (continuation along the
pattern), adds the servo dead band, play, noise and quantisation of :class:`EncoderModel`, and
returns a :class:`~ankle_ocp.formats.session.Session`.
"""
from __future__ import annotations

import numpy as np

from ankle_ocp.chain import ChainModel, solve_path
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.session import Session
from ankle_ocp.model import DEFAULT_POSITIONS, PatientModel


def simulate_session(truth: PatientModel, pattern_deg: np.ndarray, encoders: EncoderModel | None = None,
                     seed: int = 0, positions: bool = False) -> tuple[Session, dict]:
    """Simulate readings at each (ψ, θ) of ``pattern_deg``; returns the session and the ground truth."""
    enc = encoders or EncoderModel.paper()
    rng = np.random.default_rng(seed)
    psi_cmd, theta_cmd = pattern_deg[:, 0].astype(float), pattern_deg[:, 1].astype(float)
    psi, theta = enc.settle_gimbals(psi_cmd, theta_cmd, rng)
    lag_p, lag_t = enc.play_offsets(psi_cmd, theta_cmd)
    pos = truth.positions_rig() if truth.positions is not None else DEFAULT_POSITIONS.as_arrays()
    poses = solve_path(ChainModel(truth.ttj_axis_rig(), truth.stj_axis_rig(), pos), psi + lag_p, theta + lag_t)
    phi = np.array([p.phi_deg for p in poses])
    readings = enc.read(psi, theta, phi, rng)
    heel = None
    if positions:
        heel = np.array([p.heel_mm for p in poses])
        if enc.heel_noise_mm > 0:
            heel = heel + rng.normal(0.0, enc.heel_noise_mm, heel.shape)
    session = Session(readings[:, 0], readings[:, 1], readings[:, 2], heel, None, source="simulated")
    gt = {"alpha_deg": np.array([p.alpha_deg for p in poses]), "beta_deg": np.array([p.beta_deg for p in poses]),
          "psi_true_deg": psi + lag_p, "theta_true_deg": theta + lag_t, "phi_true_deg": phi}
    return session, gt
