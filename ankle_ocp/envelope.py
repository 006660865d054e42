"""The joint-space safety envelope the host checks while the rig moves (every setpoint, every
telemetry pose): the patient's ROM in the joints' own terms, plus a margin.

* :class:`ModelEnvelope` (a patient model exists: ``run``): a setpoint (ψ, θ) is mapped to (α, β)
  through the closed chain (:func:`ankle_ocp.chain.solve_chains`), a measured pose (ψ, θ, φ) by
  splitting the foot's orientation about the model's axes
  (:func:`ankle_ocp.chain.decompose_orientations`); DF/PF = ±α, INV/EV = ±β with the model's
  clinical signs. The margin is :data:`TOLERANCE_DEG` (encoder counts, servo dead band) plus the
  model's uncertainty: a 95 % axis cone of c degrees can move a joint read about the model's axis
  by up to sin(c) of the rotation, taken at the largest ROM angle.
* :class:`PopulationEnvelope` (no model yet: ``acquire``, the first design stage): the foot's
  rotation from neutral is bounded by the smallest rotation at which any plausible pair of axes
  (the anatomy prior's mean and its ±2 sd cubature points, :mod:`ankle_ocp.anatomy`) reaches the
  edge of the ROM; margin :data:`TOLERANCE_DEG`.

Both take arrays (a whole trajectory or plan at once, or the rows of one control tick) and return
the worst :class:`Excess`; ``excess.breached`` when it is past the limit by more than the margin
(the first such sample of the batch).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ankle_ocp.anatomy import AXIS_PRIOR_MEAN_DEG, AXIS_PRIOR_SD_DEG
from ankle_ocp.chain import ChainModel, decompose_orientations, solve_chains
from ankle_ocp.formats.runlog import platform_quaternions
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom

#: measurement tolerance of the joint angles of a correctly followed pose (deg): gimbal counts of
#: 0.25°, the platform's 0.09°, the servo's dead band and a small tracking error
TOLERANCE_DEG = 1.0
JOINTS = ("DF", "PF", "INV", "EV")


@dataclass(frozen=True)
class Excess:
    """The worst sample of a batch: ``value_deg`` of ``what`` against ``limit_deg`` (+ margin)."""

    what: str                 #: DF, PF, INV, EV, "rotation" (population) or "unreachable"
    value_deg: float
    limit_deg: float
    margin_deg: float
    measured: bool            #: telemetry (True) or setpoint (False)
    index: int                #: row of the batch
    detail: str = ""

    @property
    def past_deg(self) -> float:
        """How far past the ROM (or the population bound); negative while inside."""
        return self.value_deg - self.limit_deg

    @property
    def breached(self) -> bool:
        return not self.past_deg <= self.margin_deg

    def line(self, when: str) -> str:
        """One line: which joint, how far past, when."""
        src = "measured" if self.measured else "setpoint"
        if self.what == "unreachable":
            return f"joint-space envelope: {src} {when}: {self.detail}"
        if self.what == "rotation":
            return (f"joint-space envelope: {src} foot rotation {self.value_deg:.2f} deg from neutral {when}, "
                    f"{self.past_deg:.2f} deg past the population bound {self.limit_deg:.2f} deg "
                    f"(margin {self.margin_deg:.2f} deg; {self.detail})")
        return (f"joint-space envelope: {src} {self.what} {self.value_deg:.2f} deg {when}, {self.past_deg:.2f} deg past "
                f"the ROM {self.what} {self.limit_deg:g} deg (margin {self.margin_deg:.2f} deg)")


def _worst(past: np.ndarray, margin: float) -> int:
    """Index of the first sample past the margin, else of the largest excess."""
    over = np.nonzero(~(past <= margin))[0]
    return int(over[0]) if len(over) else int(np.argmax(past))


def _rom_tuple(rom: Rom) -> tuple[float, float, float, float]:
    return (float(rom.df), float(rom.pf), float(rom.inv), float(rom.ev))


class ModelEnvelope:
    """The ROM about the patient model's own axes (see the module docstring)."""

    kind = "model"

    def __init__(self, model: PatientModel, rom: Rom, tolerance_deg: float = TOLERANCE_DEG):
        self.model, self.rom = model, rom
        self.chain = ChainModel.from_patient(model, with_positions=False)
        self.signs = model.clinical_signs()
        cones = [c for c in (model.ttj_ci95_deg, model.stj_ci95_deg) if c is not None]
        self.cone_deg = max(cones) if cones else None
        self.uncertainty_deg = max(_rom_tuple(rom)) * math.sin(math.radians(self.cone_deg or 0.0))
        self.margin_deg = tolerance_deg + self.uncertainty_deg
        self.tolerance_deg = tolerance_deg

    def describe(self) -> str:
        cone = f"95% cones up to {self.cone_deg:.2f} deg" if self.cone_deg is not None else "no 95% cones in the model"
        return (f"model (joint angles about the model's TTJ/STJ), ROM DF {self.rom.df:g} / PF {self.rom.pf:g} / "
                f"INV {self.rom.inv:g} / EV {self.rom.ev:g} deg, margin {self.margin_deg:.2f} deg = "
                f"{self.tolerance_deg:g} tolerance + {self.uncertainty_deg:.2f} model uncertainty ({cone})")

    def _excess(self, ab_rad: np.ndarray, measured: bool) -> Excess:
        s_df, s_inv = self.signs
        a, b = np.degrees(ab_rad[:, 0]) * s_df, np.degrees(ab_rad[:, 1]) * s_inv
        clinical = np.column_stack([a, -a, b, -b])                    # DF, PF, INV, EV reached
        past = clinical - np.asarray(_rom_tuple(self.rom))
        k = _worst(past.max(1), self.margin_deg)
        j = int(np.argmax(past[k]))
        return Excess(JOINTS[j], float(clinical[k, j]), _rom_tuple(self.rom)[j], self.margin_deg, measured, k)

    def setpoints(self, psi_deg, theta_deg) -> Excess:
        """The worst of the commanded gimbal poses (the joint angles the chain forces)."""
        psi, theta = np.ravel(np.asarray(psi_deg, float)), np.ravel(np.asarray(theta_deg, float))
        states, ok = solve_chains(self.chain, psi, theta, min_conditioning=0.0)
        if not ok.all():
            k = int(np.argmin(ok))
            return Excess("unreachable", math.inf, 0.0, self.margin_deg, False, k,
                          f"no ankle pose of the model reaches psi {psi[k]:.2f}, theta {theta[k]:.2f} deg")
        return self._excess(states[:, :2], False)

    def measured(self, psi_deg, theta_deg, phi_deg) -> Excess:
        """The worst of the measured poses (orientation split about the model's axes)."""
        ab, _ = decompose_orientations(self.chain, psi_deg, theta_deg, phi_deg)
        return self._excess(ab, True)


def prior_points(side: str = "right") -> list[PatientModel]:
    """The plausible patients: the prior's mean and its ±2 sd cubature points (the same set the
    excitation design keeps inside the ROM by default)."""
    mu, sd = np.asarray(AXIS_PRIOR_MEAN_DEG, float), np.asarray(AXIS_PRIOR_SD_DEG, float)
    pts = [mu] + [mu + s * 2.0 * sd[j] * np.eye(4)[j] for j in range(4) for s in (1.0, -1.0)]
    return [PatientModel(*p, side=side) for p in pts]


def _foot_rotation_deg(model: PatientModel, alpha_rad: np.ndarray, beta_rad: np.ndarray) -> np.ndarray:
    """Rotation angle from neutral of ``R(T,α)·R(S,β)`` (quaternion product, scalar part)."""
    c = float(model.ttj_axis_rig() @ model.stj_axis_rig())
    w = np.cos(alpha_rad / 2) * np.cos(beta_rad / 2) - np.sin(alpha_rad / 2) * np.sin(beta_rad / 2) * c
    return 2.0 * np.degrees(np.arccos(np.clip(np.abs(w), 0.0, 1.0)))


@lru_cache(maxsize=16)
def population_bound(rom: tuple[float, float, float, float], side: str = "right") -> tuple[float, str]:
    """(bound, which): the smallest foot rotation from neutral (deg) at which a plausible patient's
    joint reaches the ROM's edge (sampled densely along the edge of the (α, β) box), and a phrase
    saying which joint and patient set it."""
    df, pf, inv, ev = rom
    s = np.linspace(0.0, 1.0, 361)
    edges = {"DF": (np.full_like(s, df), -ev + (inv + ev) * s), "PF": (np.full_like(s, -pf), -ev + (inv + ev) * s),
             "INV": (-pf + (df + pf) * s, np.full_like(s, inv)), "EV": (-pf + (df + pf) * s, np.full_like(s, -ev))}
    best, which = math.inf, ""
    for m in prior_points(side):
        s_df, s_inv = m.clinical_signs()
        for joint, (dfv, invv) in edges.items():
            r = float(_foot_rotation_deg(m, np.radians(s_df * dfv), np.radians(s_inv * invv)).min())
            if r < best:
                axes = ",".join(f"{v:.1f}" for v in (m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg))
                best, which = r, f"beyond it the plausible axes {axes} reach {joint} {dict(zip(JOINTS, rom))[joint]:g} deg"
    return best, which


class PopulationEnvelope:
    """The foot's rotation from neutral, bounded for every plausible patient (module docstring)."""

    kind = "population"

    def __init__(self, rom: Rom, side: str = "right", tolerance_deg: float = TOLERANCE_DEG):
        self.rom, self.side = rom, side
        self.bound_deg, self.which = population_bound(_rom_tuple(rom), side)
        self.margin_deg = tolerance_deg
        self.chains = [(m, ChainModel.from_patient(m, with_positions=False)) for m in prior_points(side)]

    def describe(self) -> str:
        return (f"population (no model: the foot's rotation from neutral at most {self.bound_deg:.2f} deg, the "
                f"smallest at which a plausible patient of the anatomy prior (mean and +-2 sd points, {self.side} "
                f"foot) reaches the ROM DF {self.rom.df:g} / PF {self.rom.pf:g} / INV {self.rom.inv:g} / "
                f"EV {self.rom.ev:g} deg), margin {self.margin_deg:.2f} deg")

    def _excess(self, rot_deg: np.ndarray, measured: bool) -> Excess:
        k = _worst(rot_deg - self.bound_deg, self.margin_deg)
        return Excess("rotation", float(rot_deg[k]), self.bound_deg, self.margin_deg, measured, k, self.which)

    def setpoints(self, psi_deg, theta_deg) -> Excess:
        """The largest foot rotation any plausible patient's chain makes of the commanded poses."""
        psi, theta = np.ravel(np.asarray(psi_deg, float)), np.ravel(np.asarray(theta_deg, float))
        rot = np.zeros(len(psi))
        for m, chain in self.chains:
            states, ok = solve_chains(chain, psi, theta, min_conditioning=0.0)
            r = _foot_rotation_deg(m, states[:, 0], states[:, 1])
            rot = np.maximum(rot, np.where(ok, r, math.inf))
        return self._excess(rot, False)

    def measured(self, psi_deg, theta_deg, phi_deg) -> Excess:
        q = platform_quaternions(*(np.ravel(np.asarray(x, float)) for x in (psi_deg, theta_deg, phi_deg)))
        return self._excess(2.0 * np.degrees(np.arccos(np.clip(np.abs(q[:, 0]), 0.0, 1.0))), True)


Envelope = ModelEnvelope | PopulationEnvelope
