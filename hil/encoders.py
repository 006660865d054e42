"""What the rig's sensors make of the true pose: quantisation, noise, play.

The paper's rig counts quadrature ×4: 360 pulses/rev gimbal encoders → 1440 counts/rev (0.25°),
1024 pulses/rev on the platform → 4096 counts/rev (≈0.088°). A servoed gimbal settles somewhere
within a count of its setpoint, so the true angle is uniformly spread over one quantisation cell
around the reading: the reading error is uniform with σ = step/√12 (what the Cramér-Rao numbers in
reference-values.md assume). Optional extras: Gaussian noise on every reading, gear/strap play
(backlash: the foot lags the gimbal ring by ±b/2 depending on the direction it was last moved), and
heel-position noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GIMBAL_COUNTS_PER_REV = 1440
PLATFORM_COUNTS_PER_REV = 4096


@dataclass(frozen=True)
class EncoderModel:
    """Measurement model of the rig; ``exact()`` for noiseless data, ``paper()`` for the paper's rig."""

    gimbal_counts_per_rev: int | None = GIMBAL_COUNTS_PER_REV
    platform_counts_per_rev: int | None = PLATFORM_COUNTS_PER_REV
    noise_deg: float = 0.0
    backlash_deg: float = 0.0
    heel_noise_mm: float = 0.0

    @classmethod
    def exact(cls) -> "EncoderModel":
        return cls(None, None)

    @classmethod
    def paper(cls, **kw) -> "EncoderModel":
        return cls(GIMBAL_COUNTS_PER_REV, PLATFORM_COUNTS_PER_REV, **kw)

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
        play = np.array([self.backlash_deg / 2, self.backlash_deg / 2, 0.0])
        s = np.sqrt(q ** 2 + self.noise_deg ** 2 + play ** 2)
        return np.where(s > 0, s, 1e-4)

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
