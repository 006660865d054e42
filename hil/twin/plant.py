"""What the twin's firmware drives and reads: the gimbal mechanism with the patient's foot in it.

Per gimbal a DC motor (12 V L298N drive, R, Ke = Kt, inertia, viscous and Coulomb friction; the
parameters of hil/emulator/ankle_emu.c) behind a 1:548 worm gear that is not back-drivable, with
optional backlash; encoders ×4 quadrature (1440 counts/rev on the gimbals, 4096 on the platform).
The platform yaw φ is passive: the hidden patient's ankle closes the chain
(:func:`ankle_ocp.chain.solve_chain`), solved at the instants the firmware reports telemetry.

``platform_lag_s`` delays the platform yaw encoder against the gimbal encoders (foot and platform
compliance: the passive platform follows the gimbals late), linearly interpolated between the
instants the chain is solved at.
"""
from __future__ import annotations

import collections
import math
from typing import Sequence

import numpy as np

from ankle_ocp.chain import ChainError, ChainModel, ChainPose, solve_chain
from ankle_ocp.model import PatientModel

# ---- hil/emulator/ankle_emu.c (MOTOR) -----------------------------------------------------------
VS, DROP, R_OHM, K_T = 12.0, 1.4, 4.0, 12.0 / 628.3
J_MOTOR, B_VISC, TC_COULOMB, GEAR = 2.0e-6, 1.0e-6, 4.0e-3, 548.0
PLANT_SUBSTEPS = 4                       #: plant steps per 1 ms control tick (0.25 ms each)


class Gimbal:
    """One driven gimbal: its motor (rad/s, rad, V), the gimbal angle after the backlash (rad),
    this unit's worm-gear Coulomb friction (N m at the motor) and a jam (test hook)."""

    __slots__ = ("w", "th", "q", "blocked", "v", "tc")

    def __init__(self):
        self.w = self.th = self.q = 0.0   # motor rad/s, motor rad, gimbal rad
        self.v = 0.0
        self.tc = TC_COULOMB
        self.blocked = False


class Plant:
    """Two motor-driven gimbals, three encoders and the hidden patient's foot.

    ``seed=None`` is the nominal plant. An integer ``seed`` draws each worm gear's Coulomb
    friction (±15 % uniform) and, with ``backlash_deg`` > 0, where each motor sits inside the gear
    play at start. ``start_deg`` = the gimbals' (ψ, θ) at start."""

    def __init__(self, patient: PatientModel, cpr: Sequence[int], backlash_deg: float = 0.0, seed: int | None = None,
                 start_deg: tuple[float, float] = (0.0, 0.0), platform_lag_s: float = 0.0):
        self.cpr = tuple(int(c) for c in cpr)
        self.platform_lag_s = float(platform_lag_s)
        self.chain = ChainModel.from_patient(patient, with_positions=False)
        self.chain_data = self.chain.create_data()
        self.pose: ChainPose | None = None
        self.gimbals = (Gimbal(), Gimbal())
        self.backlash_rad = math.radians(float(backlash_deg))
        if seed is None:
            play_pos, fric = (0.0, 0.0), (1.0, 1.0)
        else:
            rng = np.random.default_rng(seed)
            fric = tuple(rng.uniform(0.85, 1.15, 2))
            play_pos = tuple(rng.uniform(-0.5, 0.5, 2) * self.backlash_rad)
        for g, s, pp, f in zip(self.gimbals, start_deg, play_pos, fric):
            g.q = math.radians(s)
            g.th = (g.q + pp) * GEAR
            g.tc = TC_COULOMB * f
        self.phi = 0.0                        # true platform yaw, rad
        self.update_pose()
        self.phi_read = self.phi              # the yaw the platform encoder sees (platform_lag_s late)
        self._phi_hist: collections.deque = collections.deque()   # (t, yaw) at the solve instants

    # ---- encoders ------------------------------------------------------------------------------
    def count(self, i: int) -> int:
        """Absolute count of encoder ``i`` (ψ, θ, φ), rounded to the nearest."""
        step = 2 * math.pi / self.cpr[i]
        ang = self.gimbals[i].q if i < 2 else self.phi_read
        return int(math.floor(ang / step + 0.5))

    # ---- motors, worm gears, backlash ------------------------------------------------------------
    def step(self, duties: tuple[int, int], dt_tick: float) -> None:
        """Drive both motors at ``duties`` (of 255) for one control tick."""
        dt = dt_tick / PLANT_SUBSTEPS
        h = self.backlash_rad / 2
        for a, d in zip(self.gimbals, duties):
            v = 0.0 if d == 0 else d / 255.0 * (VS - DROP)
            a.v = v
            w, th = a.w, a.th
            for _ in range(PLANT_SUBSTEPS):
                i_m = 0.0 if d == 0 else (v - K_T * w) / R_OHM     # L/R = 0.375 ms: quasi-static
                tau = K_T * i_m
                if a.blocked:
                    w = 0.0
                elif not (w == 0.0 and abs(tau) <= a.tc):
                    sg = (1.0 if w > 0 else -1.0) if w != 0.0 else (1.0 if tau > 0 else -1.0)
                    wn = w + (tau - sg * a.tc - B_VISC * w) / J_MOTOR * dt
                    if w != 0.0 and wn * w < 0:
                        wn = 0.0
                    w = wn
                th += w * dt
            a.w, a.th = w, th
            x = th / GEAR
            if x - a.q > h:
                a.q = x - h
            elif x - a.q < -h:
                a.q = x + h

    # ---- the foot on the closed chain ----------------------------------------------------------
    def update_pose(self) -> None:
        """Solve the chain at the gimbals' pose: the foot's (α, β) and the platform yaw."""
        try:
            self.pose = solve_chain(self.chain, self.chain_data, math.degrees(self.gimbals[0].q),
                                    math.degrees(self.gimbals[1].q))
            self.phi = math.radians(self.pose.phi_deg)
        except ChainError:
            pass                                    # the foot cannot follow: the yaw stays put

    def sample(self, t: float) -> None:
        """At a telemetry instant ``t`` (simulated s): solve the chain and move the platform
        encoder's yaw on (the true yaw ``platform_lag_s`` ago, interpolated)."""
        self.update_pose()
        if self.platform_lag_s <= 0.0:
            self.phi_read = self.phi
            return
        h = self._phi_hist
        h.append((t, self.phi))
        want = t - self.platform_lag_s
        while len(h) > 2 and h[1][0] <= want:
            h.popleft()
        (t0, p0), (t1, p1) = h[0], h[1] if len(h) > 1 else h[0]
        if want <= t0 or t1 <= t0:
            self.phi_read = p0
        else:
            self.phi_read = p0 + (p1 - p0) * min(1.0, (want - t0) / (t1 - t0))
