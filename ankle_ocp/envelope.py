"""The joint-space safety envelope the host checks while the rig moves (every setpoint, every
telemetry pose): the patient's ROM in the joints' own terms, plus a margin.

* :class:`ModelEnvelope` (a patient model exists: ``run``): a setpoint (ψ, θ) is mapped to (α, β)
  through the closed chain (:func:`ankle_ocp.chain.solve_chains`), a measured pose (ψ, θ, φ) by
  splitting the foot's orientation about the model's axes
  (:func:`ankle_ocp.chain.decompose_orientations`); DF/PF = ±α, INV/EV = ±β with the model's
  clinical signs. The margin is :data:`TOLERANCE_DEG` (encoder counts, servo dead band) plus the
  model's uncertainty: a 95 % axis cone of c degrees can move a joint read about the model's axis
  by up to sin(c) of the rotation, taken at the largest ROM angle.
* :class:`PopulationEnvelope` (no model yet: ``acquire``, the first design stage): the ROM of each
  plausible patient (the anatomy prior's mean and its ±2 sd cubature points,
  :mod:`ankle_ocp.anatomy`, the set the first design stage keeps inside the ROM), their joint
  angles solved from the commanded and from the measured gimbal angles (one batched chain,
  :func:`ankle_ocp.chain.solve_chains_batch`); margin :data:`TOLERANCE_DEG`.

Commands get no margin beyond :data:`SETPOINT_TOLERANCE_DEG`: the servo's error and the encoders
come on top of a command, so a command already at ROM + margin would take the foot past it.
Both take arrays (a whole trajectory or plan at once, or the rows of one control tick) and return
the worst :class:`Excess`; ``excess.breached`` when it is past the limit by more than its margin
(the first such sample of the batch).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
import numpy as np

from ankle_ocp.anatomy import AXIS_PRIOR_MEAN_DEG, AXIS_PRIOR_SD_DEG
from ankle_ocp.chain import ChainModel, decompose_orientations, solve_chains, solve_chains_batch
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom

#: measurement tolerance of the joint angles of a correctly followed pose (deg): gimbal counts of
#: 0.25°, the platform's 0.09°, the servo's dead band and a small tracking error
TOLERANCE_DEG = 1.0
#: commanded joint angles may pass the ROM by this much only (the planner's and the design's
#: numerical tolerance): the margin above is for what the servo and the encoders add to a command
SETPOINT_TOLERANCE_DEG = 0.1
#: the population envelope judges a pose by its most favourable version within these (deg): a
#: reading within one encoder count (quantisation and the servo's in-position band), a command
#: within half a count (an acquisition places each pose on the count grid); at the edge of a wide
#: prior a joint can move several degrees per gimbal degree
READING_TOL_DEG = 0.25
COMMAND_TOL_DEG = 0.125


def _box(tol: float) -> tuple[tuple[float, float], ...]:
    """The reading itself first, then the corners and edge midpoints of the ±tol box."""
    return tuple((dp, dt) for dp in (0.0, tol, -tol) for dt in (0.0, tol, -tol))
JOINTS = ("DF", "PF", "INV", "EV")


@dataclass(frozen=True)
class Excess:
    """The worst sample of a batch: ``value_deg`` of ``what`` against ``limit_deg`` (+ margin)."""

    what: str                 #: DF, PF, INV, EV or "unreachable"
    value_deg: float
    limit_deg: float
    margin_deg: float
    measured: bool            #: telemetry (True) or setpoint (False)
    index: int                #: row of the batch
    detail: str = ""          #: which plausible patient (population), or why unreachable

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
        who = f" for {self.detail}" if self.detail else ""
        return (f"joint-space envelope: {src} {self.what} {self.value_deg:.2f} deg{who} {when}, {self.past_deg:.2f} deg "
                f"past the ROM {self.what} {self.limit_deg:g} deg (margin {self.margin_deg:.2f} deg)")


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
                f"{self.tolerance_deg:g} tolerance + {self.uncertainty_deg:.2f} model uncertainty ({cone}) measured, "
                f"{SETPOINT_TOLERANCE_DEG:.2f} deg commanded")

    def _clinical(self, ab_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s_df, s_inv = self.signs
        return np.degrees(ab_rad[:, 0]) * s_df, np.degrees(ab_rad[:, 1]) * s_inv

    def _excess(self, ab_rad: np.ndarray, measured: bool) -> Excess:
        a, b = self._clinical(ab_rad)
        clinical = np.column_stack([a, -a, b, -b])                    # DF, PF, INV, EV reached
        past = clinical - np.asarray(_rom_tuple(self.rom))
        margin = self.margin_deg if measured else SETPOINT_TOLERANCE_DEG
        k = _worst(past.max(1), margin)
        j = int(np.argmax(past[k]))
        return Excess(JOINTS[j], float(clinical[k, j]), _rom_tuple(self.rom)[j], margin, measured, k)

    def setpoints(self, psi_deg, theta_deg) -> Excess:
        """The worst of the commanded gimbal poses (the joint angles the chain forces)."""
        psi, theta = np.ravel(np.asarray(psi_deg, float)), np.ravel(np.asarray(theta_deg, float))
        states, ok = solve_chains(self.chain, psi, theta, min_conditioning=0.0)
        if not ok.all():
            k = int(np.argmin(ok))
            return Excess("unreachable", math.inf, 0.0, SETPOINT_TOLERANCE_DEG, False, k,
                          f"no ankle pose of the model reaches psi {psi[k]:.2f}, theta {theta[k]:.2f} deg")
        return self._excess(states[:, :2], False)

    def measured(self, psi_deg, theta_deg, phi_deg) -> Excess:
        """The worst of the measured poses (orientation split about the model's axes)."""
        ab, _ = decompose_orientations(self.chain, psi_deg, theta_deg, phi_deg)
        return self._excess(ab, True)

    def joint_angles(self, psi_deg, theta_deg, phi_deg) -> np.ndarray:
        """(m, 2) measured joint angles about the model's axes in degrees, DF and INV positive."""
        ab, _ = decompose_orientations(self.chain, psi_deg, theta_deg, phi_deg)
        return np.column_stack(self._clinical(ab))


def prior_points(side: str = "right", mean_deg=AXIS_PRIOR_MEAN_DEG, sd_deg=AXIS_PRIOR_SD_DEG) -> list[PatientModel]:
    """The plausible patients: a prior's mean and its ±2 sd cubature points (anatomical angles; the
    same set the excitation design keeps inside the ROM by default). Default: the anatomy prior."""
    mu, sd = np.asarray(mean_deg, float), np.asarray(sd_deg, float)
    pts = [mu] + [mu + s * 2.0 * sd[j] * np.eye(4)[j] for j in range(4) for s in (1.0, -1.0)]
    return [PatientModel(*p, side=side) for p in pts]


class PopulationEnvelope:
    """The ROM of every plausible patient at the gimbal angles (module docstring)."""

    kind = "population"

    def __init__(self, rom: Rom, side: str = "right", tolerance_deg: float = TOLERANCE_DEG, *,
                 mean_deg=AXIS_PRIOR_MEAN_DEG, sd_deg=AXIS_PRIOR_SD_DEG, prior: str = "the anatomy prior"):
        self.rom, self.side, self.prior = rom, side, prior
        self.points = prior_points(side, mean_deg, sd_deg)
        chains = [ChainModel.from_patient(m, with_positions=False) for m in self.points]
        self.ttj, self.stj = np.array([c.ttj for c in chains]), np.array([c.stj for c in chains])
        self.signs = np.array([m.clinical_signs() for m in self.points], float)     # (k, 2)
        self.margin_deg = tolerance_deg

    def describe(self) -> str:
        return (f"population (the joint angles of each plausible patient of {self.prior}, its mean "
                f"and +-2 sd points, {self.side} foot, at the commanded and the measured gimbal angles), ROM "
                f"DF {self.rom.df:g} / PF {self.rom.pf:g} / INV {self.rom.inv:g} / EV {self.rom.ev:g} deg, margin "
                f"{self.margin_deg:.2f} deg measured, {SETPOINT_TOLERANCE_DEG:.2f} deg commanded")

    def _axes(self, p: int) -> str:
        m = self.points[p]
        return ",".join(f"{v:.1f}" for v in (m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg))

    def _excess(self, psi_deg, theta_deg, measured: bool) -> Excess:
        psi, theta = np.ravel(np.asarray(psi_deg, float)), np.ravel(np.asarray(theta_deg, float))
        margin = self.margin_deg if measured else SETPOINT_TOLERANCE_DEG
        rom = np.asarray(_rom_tuple(self.rom))
        best = None                     # per sample, the most favourable reading (measured) or command
        tol = READING_TOL_DEG if measured else COMMAND_TOL_DEG
        for dp, dt in _box(tol):
            st, ok = solve_chains_batch(self.ttj, self.stj, psi + dp, theta + dt, steps=1, min_conditioning=0.0,
                                        yaw=False)
            a, b = np.degrees(st[..., 0]) * self.signs[:, :1], np.degrees(st[..., 1]) * self.signs[:, 1:]
            clinical = np.stack([a, -a, b, -b], axis=-1)                          # (k, m, 4) DF, PF, INV, EV
            past = np.where(ok[..., None], clinical - rom, math.inf)
            worst = past.max(axis=(0, 2))
            if best is None:
                best = [worst, clinical, past, ok]
                if not np.any(worst > margin):
                    break                   # inside as commanded or read: the box cannot matter
            else:
                take = worst < best[0]
                best[0] = np.where(take, worst, best[0])
                for i, x in ((1, clinical), (2, past), (3, ok)):
                    best[i][:, take] = x[:, take]
        worst, clinical, past, ok = best
        n = _worst(worst, margin)
        p, j = np.unravel_index(int(np.argmax(past[:, n])), past[:, n].shape)
        if not ok[p, n]:
            return Excess("unreachable", math.inf, 0.0, margin, measured, n,
                          f"the plausible patient {self._axes(p)} has no ankle pose at psi {psi[n]:.2f}, "
                          f"theta {theta[n]:.2f} deg")
        return Excess(JOINTS[j], float(clinical[p, n, j]), _rom_tuple(self.rom)[j], margin, measured, n,
                      f"the plausible patient {self._axes(p)}")

    def setpoints(self, psi_deg, theta_deg) -> Excess:
        """The worst joint angle any plausible patient's chain takes at the commanded poses (each
        at its most favourable within :data:`COMMAND_TOL_DEG`)."""
        return self._excess(psi_deg, theta_deg, False)

    def measured(self, psi_deg, theta_deg, phi_deg) -> Excess:
        """The same at the measured gimbal angles, read as favourably as their last count allows
        (:data:`READING_TOL_DEG`: at the edge of a wide prior a joint can move several degrees per
        gimbal degree). The platform yaw cannot be checked without a model: it differs by up to
        tens of degrees between plausible patients."""
        return self._excess(psi_deg, theta_deg, True)


Envelope = ModelEnvelope | PopulationEnvelope
