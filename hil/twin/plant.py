"""What the twin's firmware drives and reads: the gimbal mechanism with the patient's foot in it.

Per gimbal a DC motor (12 V L298N drive, R, Ke = Kt, inertia, viscous and Coulomb friction; the
parameters of hil/emulator/ankle_emu.c) behind a 1:548 worm gear that is not back-drivable, with
optional backlash; encoders ×4 quadrature (1440 counts/rev on the gimbals, 4096 on the platform).

Each bridge's current flows through its 0.5 Ω sense resistor while the bridge conducts (|duty| of
the time, in this average model), through the RC filter (2.2 ms) into the ADC (2.56 V reference,
4 samples per motor per tick): what the firmware's current sensing reads (hil/firmware/WIRING.md
§8). The worm gear's friction grows with the load it carries: driving into the foot the motor
delivers the load over the forward efficiency η (0.4); backing away from it, the self-locking
gear still needs load·(1/η − 2) of the motor (the load helps, the friction it causes resists), so
the current while backing off falls as the foot unloads.
The platform yaw φ is passive: the hidden patient's ankle closes the chain
(:func:`ankle_ocp.chain.solve_chain`), solved at the instants the firmware reports telemetry, and
at every tick while the foot is near the end of its range or near a pose it cannot take.

The foot resists (what the real rig would feel, and why the twin models it): a strapped foot taken
past its range of motion is held by its passive tissues, whose moment grows roughly exponentially
with the excess (here ``FOOT_M0_NM·(exp(x/FOOT_X0_DEG) − 1)`` per joint, zero inside the ROM: about
6 N·m 2° beyond, 50 N·m 4° beyond). The rig has no force sensor and its worm gears are not
back-drivable, so the patient cannot push back: the motors drive the foot on until the tissues'
moment, mapped to the gimbals through the chain (:func:`ankle_ocp.chain.joint_jacobian`), exceeds
what motor and worm can deliver (about 10 N·m at a gimbal at full drive), and then stall with the
foot a few degrees past its ROM, held there by the self-locking gear. The firmware's stall check
(≥ 200/255 drive for 400 ms without a count) is then the only thing that cuts the motors. A pose
the foot cannot take at all (no solution of the chain: its long axis cannot point that way) is a
rigid stop: the gimbal that would enter it does not move, and the motor stalls against it.
``foot_rom=None`` models no ROM (the unreachable poses still stop the gimbals).

``platform_lag_s`` delays the platform yaw encoder against the gimbal encoders (foot and platform
compliance: the passive platform follows the gimbals late), linearly interpolated between the
instants the chain is solved at.
"""
from __future__ import annotations

import collections
import math
from typing import Sequence

import numpy as np

from ankle_ocp.chain import ChainError, ChainModel, ChainPose, joint_jacobian, solve_chain
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom

# ---- hil/emulator/ankle_emu.c (MOTOR) -----------------------------------------------------------
VS, DROP, R_OHM, K_T = 12.0, 1.4, 4.0, 12.0 / 628.3
J_MOTOR, B_VISC, TC_COULOMB, GEAR = 2.0e-6, 1.0e-6, 4.0e-3, 548.0
PLANT_SUBSTEPS = 4                       #: plant steps per 1 ms control tick (0.25 ms each)
#: forward efficiency of the worm gears under load (a self-locking worm has less than 0.5)
WORM_EFFICIENCY = 0.4
#: backing away from a load the worm still needs this fraction of it at the motor (its friction
#: grows with the load: 1/η − 1 of it, less the load itself, which now helps)
WORM_BACK = 1.0 / WORM_EFFICIENCY - 2.0
# ---- the current sense (hil/emulator/ankle_emu.c SENSE; WIRING.md §8) -------------------------------
R_SENSE_OHM = 0.5                        #: in series with the bridge while it conducts
SENSE_RC_S = 4.7e3 * 470e-9              #: the RC filter into A0/A1 (2.2 ms)
ADC_VREF_MV = 2560                       #: the ADC's internal reference
ADC_MAX = 1023

# ---- the foot -----------------------------------------------------------------------------------
FOOT_M0_NM = 1.0                         #: scale of the passive joint moment beyond the ROM, N m
FOOT_X0_DEG = 1.0                        #: ... which grows e-fold per this many degrees of excess
FOOT_EXCESS_MAX_DEG = 60.0               #: the excess is capped here in the law (no overflow)
WATCH_ROM_DEG = 3.0                      #: solve the chain every tick within this of the ROM's edge
WATCH_CONDITIONING = 0.3                 #: ... or this close to where the foot stops following


def adc_reading(mv: float, sense: str = "ok") -> int:
    """One ADC sample of the sense voltage (mV), as simavr converts it: whole millivolts scaled
    by 1023/Vref, clipped to 10 bits; a broken wire reads 0 (the 1 MΩ bleed), a short full scale."""
    if sense == "open":
        return 0
    if sense == "short":
        return ADC_MAX
    return min(ADC_MAX, int(round(mv)) * ADC_MAX // ADC_VREF_MV)


def passive_moment(excess_deg: float) -> float:
    """The tissues' moment (N m, ≥ 0) against a joint ``excess_deg`` beyond its ROM."""
    if excess_deg <= 0.0:
        return 0.0
    return FOOT_M0_NM * math.expm1(min(excess_deg, FOOT_EXCESS_MAX_DEG) / FOOT_X0_DEG)


class Gimbal:
    """One driven gimbal: its motor (rad/s, rad, V), the gimbal angle after the backlash (rad),
    this unit's worm-gear Coulomb friction (N m at the motor) and a jam (test hook)."""

    __slots__ = ("w", "th", "q", "blocked", "v", "tc", "i", "sense_mv", "sense", "sense_gain", "adc", "ext_nm")

    def __init__(self):
        self.w = self.th = self.q = 0.0   # motor rad/s, motor rad, gimbal rad
        self.v = 0.0
        self.i = 0.0                      # motor current, A (signed)
        self.sense_mv = 0.0               # the RC filter's output, mV
        self.sense = "ok"                 # test hook: "ok", "open" (a broken wire), "short" (full scale)
        self.sense_gain = 1.0             # test hook: a sense that reads this fraction of the current
        self.adc = (0, PLANT_SUBSTEPS)    # the last tick's ADC samples: (sum, count)
        self.ext_nm = 0.0                 # test hook: a constant torque on the gimbal (a weight), N m
        self.tc = TC_COULOMB
        self.blocked = False


class Plant:
    """Two motor-driven gimbals, three encoders and the hidden patient's foot.

    ``seed=None`` is the nominal plant. An integer ``seed`` draws each worm gear's Coulomb
    friction (±15 % uniform) and, with ``backlash_deg`` > 0, where each motor sits inside the gear
    play at start. ``start_deg`` = the gimbals' (ψ, θ) at start."""

    def __init__(self, patient: PatientModel, cpr: Sequence[int], backlash_deg: float = 0.0, seed: int | None = None,
                 start_deg: tuple[float, float] = (0.0, 0.0), platform_lag_s: float = 0.0, foot_rom: Rom | None = None):
        self.cpr = tuple(int(c) for c in cpr)
        self.platform_lag_s = float(platform_lag_s)
        self.chain = ChainModel.from_patient(patient, with_positions=False)
        self.chain_data = self.chain.create_data()
        self.pose: ChainPose | None = None
        self.foot_rom = foot_rom
        #: the ROM as joint limits, degrees: ((lo, hi) of α, (lo, hi) of β)
        self._box = None if foot_rom is None else foot_rom.joint_limits_deg(patient)
        self.load_nm = (0.0, 0.0)             # the foot's torque on the gimbals (resisting), N m
        self.moment_nm = (0.0, 0.0)           # the tissues' moment on the joints (α, β), N m
        self.stopped = 0                      # ticks a gimbal was held back at a pose the foot cannot take
        self._watch = True
        self._good: tuple[tuple[float, float], ...] | None = None   # (th, q) of each gimbal at the last solved pose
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
        self.follow()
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
        """Drive both motors at ``duties`` (of 255) for one control tick; the current sense's ADC
        samples of the tick are left in each gimbal's ``adc``."""
        dt = dt_tick / PLANT_SUBSTEPS
        h = self.backlash_rad / 2
        k_rc = dt / SENSE_RC_S
        for a, d, load_g in zip(self.gimbals, duties, self.load_nm):
            frac = abs(d) / 255.0
            v = 0.0 if d == 0 else d / 255.0 * (VS - DROP)
            r = R_OHM + R_SENSE_OHM * frac                       # the sense resistor while conducting
            a.v = v
            w, th = a.w, a.th
            # the load at the motor (magnitude) and the way it pushes (the foot's and a weight's); the
            # worm's friction grows with it
            load_g = load_g + a.ext_nm
            lm = abs(load_g) / GEAR
            push = 1.0 if load_g > 0 else -1.0
            adc_sum = 0
            for _ in range(PLANT_SUBSTEPS):
                i_m = 0.0 if d == 0 else (v - K_T * w) / r          # L/R = 0.375 ms: quasi-static
                tau = K_T * i_m
                if a.blocked:
                    w = 0.0
                else:
                    sg = (1.0 if w > 0 else -1.0) if w != 0.0 else (1.0 if tau > 0 else -1.0)
                    # into the foot (against its push) the load over η; away from it the net friction
                    res = a.tc + (lm / WORM_EFFICIENCY if sg != push else lm * WORM_BACK)
                    if not (w == 0.0 and abs(tau) <= res):           # else the self-locking gear holds
                        wn = w + (tau - sg * res - B_VISC * w) / J_MOTOR * dt
                        if w != 0.0 and wn * w < 0:
                            wn = 0.0
                        w = wn
                th += w * dt
                a.sense_mv += (R_SENSE_OHM * frac * abs(i_m) * 1000.0 - a.sense_mv) * k_rc
                adc_sum += adc_reading(a.sense_mv * a.sense_gain, a.sense)
            a.w, a.th, a.i = w, th, i_m
            a.adc = (adc_sum, PLANT_SUBSTEPS)
            x = th / GEAR
            if x - a.q > h:
                a.q = x - h
            elif x - a.q < -h:
                a.q = x + h
        if self._watch:
            self.follow()

    # ---- the foot on the closed chain ----------------------------------------------------------
    def update_pose(self) -> bool:
        """Solve the chain at the gimbals' pose: the foot's (α, β) and the platform yaw, and the
        foot's resistance there. False (nothing changed) where the foot cannot take that pose."""
        g0, g1 = self.gimbals
        if self._good is not None and self._good[0][1] == g0.q and self._good[1][1] == g1.q:
            return True                               # not moved since the last solve
        try:
            pose = solve_chain(self.chain, self.chain_data, math.degrees(g0.q), math.degrees(g1.q))
        except ChainError:
            return False
        self.pose = pose
        self.phi = math.radians(pose.phi_deg)
        self._good = ((g0.th, g0.q), (g1.th, g1.q))
        self._resist(pose)
        return True

    def _resist(self, pose: ChainPose) -> None:
        """The tissues' moments at ``pose``, their torque on the gimbals, and whether the next
        ticks must watch the foot (near the ROM's edge, or near a pose it cannot take)."""
        watch = pose.conditioning < WATCH_CONDITIONING
        moment = [0.0, 0.0]
        if self._box is not None:
            for k, (x, (lo, hi)) in enumerate(zip((pose.alpha_deg, pose.beta_deg), self._box)):
                watch = watch or x > hi - WATCH_ROM_DEG or x < lo + WATCH_ROM_DEG
                moment[k] = passive_moment(lo - x) - passive_moment(x - hi)
        self._watch = watch
        self.moment_nm = (moment[0], moment[1])
        if moment[0] == 0.0 and moment[1] == 0.0:
            self.load_nm = (0.0, 0.0)
        else:                                     # virtual work: gimbal torques = Jᵀ · joint moments
            tq = joint_jacobian(self.chain, pose).T @ np.array(moment)
            self.load_nm = (float(tq[0]), float(tq[1]))

    def follow(self) -> None:
        """The foot after a motion: solved where the gimbals are; where it cannot take that pose,
        the gimbal that moved into it is held back where the foot last was (a rigid stop, its
        motor halted), or both are if either alone would still be out of reach."""
        if self.update_pose() or self._good is None:
            return
        self.stopped += 1
        self._watch = True
        g = self.gimbals
        moved = [(g[i].th, g[i].q) for i in (0, 1)]
        for hold in ((1,), (0,), (0, 1)):
            for i in hold:
                g[i].th, g[i].q = self._good[i]
            if self.update_pose():
                for i in hold:
                    g[i].w = 0.0
                return
            for i in hold:
                g[i].th, g[i].q = moved[i]
        for i in (0, 1):                               # (not reached: the last good pose solves)
            g[i].th, g[i].q = self._good[i]
            g[i].w = 0.0

    def sample(self, t: float) -> None:
        """At a telemetry instant ``t`` (simulated s): the foot follows (see :meth:`follow`) and
        the platform encoder's yaw moves on (the true yaw ``platform_lag_s`` ago, interpolated)."""
        self.follow()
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
