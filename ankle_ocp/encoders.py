"""What the rig's sensors make of the true pose: quantisation, noise, play.

The paper's rig counts quadrature ×4: 360 pulses/rev gimbal encoders → 1440 counts/rev (0.25°),
1024 pulses/rev on the platform → 4096 counts/rev (≈0.088°). A servoed gimbal settles somewhere
within a count of its setpoint, so the true angle is uniformly spread over one quantisation cell
around the reading: the reading error is uniform with σ = step/√12 (what the Cramér-Rao numbers in
reference-values.md assume). Optional extras: Gaussian noise on every reading, gear/strap play
(backlash: the foot lags the gimbal ring by ±b/2 depending on the direction it was last moved), and
heel-position noise.

That uniform model is right for :func:`ankle_ocp.simulate.simulate_session`, which draws the rest
position uniformly, but not for the rig's firmware: it switches a gimbal's motor off as soon as the
count is within half a count of the command (``IN_POSITION_COUNTS = 0.5``), so the gimbal rests
near the *edge* of its count on the side it came from. Read as uniform, that is a bias of about
±0.4 count following the order of the poses: correlated errors that the fit partly absorbs
(χ²/dof < 1) while they bias the axes well beyond the reported sd. ``hil.acquire`` therefore makes every gimbal enter its final count the
same way (``approach="outward"``: from a pre-pose six counts nearer neutral, a full-speed
6-count step; from below for count 0), writes ``# servo_rest: edge-outward`` into the session,
and :meth:`EncoderModel.for_session` picks the matching model: the gimbal rests some coast past
the entry edge, reading − true = s·δ_g with s = +1 for a count ≥ 0, −1 below
(:meth:`EncoderModel.rest_signs`) and δ_g = (½ − coast_g)·step. How far it coasts is *not* a
constant of the firmware: it depends on the rig's friction and the approach, and differs between
the twin, the emulator and a real rig. So
:func:`identification.fit.identify` estimates δ_ψ, δ_θ with the axes (prior: coast uniform over the
half count past the edge, ``EDGE_COAST_PRIOR_*``) and the spread around it from the residuals; the
twin's coast is only the start value. :meth:`EncoderModel.rest_offset_deg` (a fixed offset) is what
``identification.robust`` subtracts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ankle_ocp.formats.session import REST_MODELS, SessionHeader

GIMBAL_COUNTS_PER_REV = 1440
PLATFORM_COUNTS_PER_REV = 4096

#: the twin's coast past the entry edge with the outward approach's 6-count final step
#: (``PRE_COUNTS``) after the motor is switched off (mean, sd; counts): the start value and the
#: reference model, not a calibration of any real rig
EDGE_COAST_COUNTS = 0.25
EDGE_COAST_SD_COUNTS = 0.013
#: what ``identify`` assumes before it has estimated them (the coast is *not* taken as known: it
#: differs from rig to rig): the start of the
#: per-gimbal rest offset (the twin's coast) and a conservative start of the spread, uniform over
#: the half count past the entry edge the gimbal can rest in (σ = 0.5/√12 count)
EDGE_SPREAD_START_COUNTS = 0.5 / math.sqrt(12.0)
#: prior of the rest offset δ = (½ − coast)·step that ``identify`` estimates per gimbal: the coast
#: uniform over the half count past the entry edge (mean 0.25 count, sd 0.5/√12 count). The data
#: pin δ_θ well, δ_ψ only weakly on some patterns, so the prior keeps δ_ψ physical and its
#: uncertainty (propagated into the axes) bounded
EDGE_COAST_PRIOR_COUNTS = 0.25
EDGE_COAST_PRIOR_SD_COUNTS = 0.5 / math.sqrt(12.0)
#: floor of the estimated spread (a handful of degrees of freedom can make it collapse)
EDGE_SPREAD_FLOOR_COUNTS = 0.02
#: the outward approach (``hil.acquire``'s default): each gimbal first goes to a pre-pose this many
#: counts on the neutral side of its final count, then steps outward into it
PRE_COUNTS = 6


def entry_sides(counts, mirrored: bool = False) -> np.ndarray:
    """The side each gimbal enters its count from on the outward approach, s = +1 from below, −1
    from above: away from neutral, count 0 from below. ``mirrored``: the counts are a left foot's
    written in the right-foot frame (θ → −θ), where the rig's θ count 0 is entered from above."""
    c = np.asarray(counts, float)
    s = np.where(c >= 0, 1.0, -1.0)
    if mirrored:
        s[..., 1] = np.where(c[..., 1] > 0, 1.0, -1.0)
    return s


def pre_pose(p: np.ndarray, mirrored: bool = False) -> np.ndarray:
    """Pre-pose of the outward approach for gimbal poses ``p`` (..., 2) in degrees: each gimbal
    ``PRE_COUNTS`` counts nearer neutral than its final count (:func:`entry_sides`)."""
    step = 360.0 / GIMBAL_COUNTS_PER_REV
    c = np.round(np.asarray(p, float) / step)
    return c * step - entry_sides(c, mirrored) * PRE_COUNTS * step


def outward_route(poses_deg: np.ndarray, mirrored: bool = False) -> np.ndarray:
    """The points the outward stop-and-go acquisition stops at, in order (``hil.acquire`` drives
    exactly these, and ``design`` checks and times them): for each pose its pre-pose (both
    gimbals), then the pose on the count grid. (2n, 2) degrees."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    step = 360.0 / GIMBAL_COUNTS_PER_REV
    return np.stack([pre_pose(P, mirrored), np.round(P / step) * step], axis=1).reshape(-1, 2)


@dataclass(frozen=True)
class EncoderModel:
    """Measurement model of the rig; ``exact()`` for noiseless data, ``paper()`` for the paper's rig."""

    gimbal_counts_per_rev: int | None = GIMBAL_COUNTS_PER_REV
    platform_counts_per_rev: int | None = PLATFORM_COUNTS_PER_REV
    noise_deg: float = 0.0
    backlash_deg: float = 0.0
    heel_noise_mm: float = 0.0
    #: where a gimbal rests inside its count: ``uniform`` (anywhere, σ = step/√12) or
    #: ``edge-outward`` (``edge_coast_counts`` ± ``edge_coast_sd_counts`` past the edge it entered by,
    #: entering away from neutral; see the module docstring)
    rest: str = "uniform"
    edge_coast_counts: float = EDGE_COAST_COUNTS
    edge_coast_sd_counts: float = EDGE_COAST_SD_COUNTS
    #: what ``identify`` and the bound assume of each gimbal's coast (ψ, θ) before the session:
    #: Gaussian prior, mean and sd in counts; by default uniform over the half count past the edge
    #: (``EDGE_COAST_PRIOR_*``). Kept wide on purpose: the data pin δ_ψ only weakly, and a tight prior
    #: makes the sd over-confident
    coast_prior_counts: tuple[float, float] = (EDGE_COAST_PRIOR_COUNTS, EDGE_COAST_PRIOR_COUNTS)
    coast_prior_sd_counts: tuple[float, float] = (EDGE_COAST_PRIOR_SD_COUNTS, EDGE_COAST_PRIOR_SD_COUNTS)
    #: where that prior comes from (recorded in the model JSON)
    coast_prior_source: str = "built-in (coast uniform over the half count past the entry edge)"
    #: the readings are a left foot's in the right-foot frame (θ → −θ; ``design`` works there): the
    #: entry side of the θ count 0 is mirrored with them (:func:`entry_sides`)
    mirrored: bool = False

    def __post_init__(self) -> None:
        if self.rest not in REST_MODELS:
            raise ValueError(f"unknown rest model {self.rest!r}; expected one of {', '.join(REST_MODELS)}")

    @classmethod
    def exact(cls) -> "EncoderModel":
        return cls(None, None)

    @classmethod
    def paper(cls, **kw) -> "EncoderModel":
        return cls(GIMBAL_COUNTS_PER_REV, PLATFORM_COUNTS_PER_REV, **kw)

    @classmethod
    def for_session(cls, comments: list[str] | None, **kw) -> "EncoderModel":
        """The paper's encoders with the rest model a session's ``# servo_rest: ...`` comment names
        (``edge-outward`` from ``hil.acquire``'s default approach; anything else, or none, is
        ``uniform``: simulated sessions, older rig sessions, ``approach="direct"``)."""
        return cls.paper(rest=SessionHeader.parse(comments).servo_rest, **kw)

    @property
    def gimbal_step_deg(self) -> float:
        return 360.0 / self.gimbal_counts_per_rev if self.gimbal_counts_per_rev else 0.0

    @property
    def platform_step_deg(self) -> float:
        return 360.0 / self.platform_counts_per_rev if self.platform_counts_per_rev else 0.0

    def sigma_deg(self) -> np.ndarray:
        """Standard deviation of each reading (ψ, θ, φ) in degrees: quantisation ⊕ noise ⊕ play.

        Backlash of width b shifts by ±b/2 with the direction of approach: σ = b/2 for a balanced
        design. Never zero, so residual weights stay finite for exact data.
        """
        q = np.array([self.gimbal_step_deg, self.gimbal_step_deg, self.platform_step_deg]) / math.sqrt(12.0)
        if self.rest == "edge-outward":
            q[:2] = self.gimbal_step_deg * self.edge_coast_sd_counts
        play = np.array([self.backlash_deg / 2, self.backlash_deg / 2, 0.0])
        s = np.sqrt(q ** 2 + self.noise_deg ** 2 + play ** 2)
        return np.where(s > 0, s, 1e-4)

    def rest_offset_deg(self, readings_deg: np.ndarray) -> np.ndarray:
        """Known part of reading − true angle, (n, 3) degrees, for readings (n, 3) (ψ, θ, φ): zero for
        ``uniform``; for ``edge-outward`` s·(½ − coast)·step on the gimbals (:meth:`rest_signs`),
        zero on the platform."""
        r = np.asarray(readings_deg, float)
        out = np.zeros_like(r)
        if self.rest == "edge-outward" and self.gimbal_counts_per_rev:
            step = self.gimbal_step_deg
            out[:, :2] = self.rest_signs(r) * (0.5 - self.edge_coast_counts) * step
        return out

    def rest_signs(self, readings_deg: np.ndarray) -> np.ndarray:
        """(n, 2) side each gimbal entered its count from, s = ±1 (:func:`entry_sides`: +1 for a
        count ≥ 0, entered from below, −1 below); zeros for ``uniform``. The reading error of an ``edge-outward`` gimbal is then s·δ with δ =
        (½ − coast)·step the same for every sample of that gimbal."""
        r = np.asarray(readings_deg, float)
        if self.rest != "edge-outward" or not self.gimbal_counts_per_rev:
            return np.zeros((len(r), 2))
        return entry_sides(np.round(r[:, :2] / self.gimbal_step_deg), self.mirrored)

    def heel_sigma_mm(self) -> float:
        return self.heel_noise_mm if self.heel_noise_mm > 0 else 0.05

    @staticmethod
    def quantise(angle_deg: np.ndarray, counts_per_rev: int | None) -> np.ndarray:
        if not counts_per_rev:
            return np.asarray(angle_deg, float)
        step = 360.0 / counts_per_rev
        return np.round(np.asarray(angle_deg, float) / step) * step

    def settle_gimbals(self, psi_cmd: np.ndarray, theta_cmd: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """True gimbal angles reached for commanded ones: within ± half a count (servo dead band)."""
        if not self.gimbal_counts_per_rev:
            return np.asarray(psi_cmd, float), np.asarray(theta_cmd, float)
        h = self.gimbal_step_deg / 2
        n = len(psi_cmd)
        return psi_cmd + rng.uniform(-h, h, n), theta_cmd + rng.uniform(-h, h, n)

    def play_offsets(self, psi: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Backlash: the foot's ring lags by b/2 opposite the last direction of motion (from neutral)."""
        if self.backlash_deg <= 0:
            return np.zeros_like(psi), np.zeros_like(theta)
        h = self.backlash_deg / 2

        def lag(x: np.ndarray) -> np.ndarray:
            prev = np.concatenate([[0.0], x[:-1]])
            direction = np.sign(x - prev)
            out = np.zeros_like(x)
            last = 0.0
            for i, dsgn in enumerate(direction):
                if dsgn != 0:
                    last = dsgn
                out[i] = -h * last
            return out

        return lag(np.asarray(psi, float)), lag(np.asarray(theta, float))

    def read(self, psi: np.ndarray, theta: np.ndarray, phi: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings (n, 3) in degrees of true angles (ψ, θ, φ): noise, then quantisation."""
        out = []
        for x, cpr in ((psi, self.gimbal_counts_per_rev), (theta, self.gimbal_counts_per_rev), (phi, self.platform_counts_per_rev)):
            x = np.asarray(x, float)
            if self.noise_deg > 0:
                x = x + rng.normal(0.0, self.noise_deg, x.shape)
            out.append(self.quantise(x, cpr))
        return np.column_stack(out)
