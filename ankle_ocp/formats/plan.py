"""Plan CSV (docs/formats.md#plan-csv) and its summary JSON (docs/formats.md#plan-summary): writing, and validated reading.

Columns ``t_s, psi_deg, theta_deg, phi_deg, alpha_deg, beta_deg, segment``; angles are written
with 9 decimals so that third differences (jerk) of the file are faithful to the plan. Lines
starting with ``#`` are comments. :func:`read_plan` is what the executor uses: it checks the
header, every number, even sampling from t = 0, and that the plan starts and ends at rest at
neutral (and, given limits, the rig range and the finite-difference limits), raising
:class:`~ankle_ocp.errors.BadInput` naming the file, row and column.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ankle_ocp import checks
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.csvtext import header_row, number_cell, read_text, split_rows
from ankle_ocp.limits import RigLimits

COLUMNS = ("t_s", "psi_deg", "theta_deg", "phi_deg", "alpha_deg", "beta_deg", "segment")
NUMERIC = COLUMNS[:-1]
REST_TOL_DEG = 1e-6


def summary_path(plan_csv: str | Path) -> Path:
    """``PLAN.csv`` → ``PLAN.summary.json`` beside it."""
    p = Path(plan_csv)
    return p.with_name(p.stem + ".summary.json")


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _sample_lines(plan) -> list[str]:
    # rounded first, then + 0.0: a tiny negative (-1e-12) is written "0.000000000", not "-0.000000000",
    # which would read back as 0 and no longer match the summary's hash
    t, g, j = plan.t, np.round(plan.gimbal, 9) + 0.0, np.round(plan.joint, 9) + 0.0
    return [f"{t[k]:.6f},{g[k, 0]:.9f},{g[k, 1]:.9f},{g[k, 2]:.9f},{j[k, 0]:.9f},{j[k, 1]:.9f},{plan.segment[k]}"
            for k in range(len(t))]


def samples_hash(plan) -> str:
    """sha256 of the plan's samples as the writer formats them (6 decimals of t, 9 of every
    angle, the segment): the same for the planner's plan and for its CSV read back, different
    as soon as one sample of the CSV is edited (the summary's ``plan_samples_hash``)."""
    return "sha256:" + hashlib.sha256(("\n".join(_sample_lines(plan)) + "\n").encode()).hexdigest()


def write_plan(plan, path: str | Path) -> None:
    """Write the plan CSV (atomically)."""
    lines = [",".join(COLUMNS)] + _sample_lines(plan)
    _atomic_write(Path(path), "\n".join(lines) + "\n")


def write_summary(plan, path: str | Path) -> None:
    _atomic_write(Path(path), json.dumps(plan.summary, indent=2) + "\n")


@dataclass
class Plan:
    """A sampled therapy plan (docs/formats.md#plan-csv): made by the planner, written by
    :func:`write_plan` (its summary by :func:`write_summary`), read back by :func:`read_plan`."""

    t: np.ndarray
    gimbal: np.ndarray   #: (n, 3) ψ, θ, φ in degrees
    joint: np.ndarray    #: (n, 2) α, β in degrees
    segment: list[str]
    dt: float
    summary: dict = field(default_factory=dict)   #: the planner's summary (empty when read back)
    limits: RigLimits | None = None               #: the limits it was planned for (None when read back)

    @property
    def psi_deg(self) -> np.ndarray:
        return self.gimbal[:, 0]

    @property
    def theta_deg(self) -> np.ndarray:
        return self.gimbal[:, 1]

    @property
    def phi_deg(self) -> np.ndarray:
        return self.gimbal[:, 2]

    @property
    def alpha_deg(self) -> np.ndarray:
        return self.joint[:, 0]

    @property
    def beta_deg(self) -> np.ndarray:
        return self.joint[:, 1]

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def __len__(self) -> int:
        return len(self.t)


def read_plan(path: str | Path, limits: RigLimits | None = None, *, tol: float = 0.01) -> Plan:
    """Read and validate a plan CSV; with ``limits`` also check range, rate and finite-difference limits."""
    path = Path(path)
    src = str(path)
    _, rows = split_rows(read_text(path, "plan CSV"))
    _, header = header_row(rows, COLUMNS, src, "plan", at_least=False, row_word="row")
    idx = {c: header.index(c) for c in COLUMNS}
    data = {c: [] for c in COLUMNS}
    for line, r in rows[1:]:
        if len(r) != len(header):
            raise BadInput(f"expected {len(header)} fields, got {len(r)}", file=src, where=f"row {line}")
        for c in NUMERIC:
            data[c].append(number_cell(r[idx[c]].strip(), src, f"row {line}, column {c}"))
        seg = r[idx["segment"]].strip()
        if not seg:
            raise BadInput("empty segment label", file=src, where=f"row {line}, column segment")
        data["segment"].append(seg)
    n = len(data["t_s"])
    lines = [ln for ln, _ in rows[1:]]
    if n < 2:
        raise BadInput(f"a plan needs at least 2 samples, got {n}", file=src)
    t = np.array(data["t_s"])
    if abs(t[0]) > 1e-9:
        raise BadInput(f"the plan must start at t = 0, got {t[0]:g}", file=src, where=f"row {lines[0]}, column t_s")
    dt = (t[-1] - t[0]) / (n - 1)
    if dt <= 0:
        raise BadInput("time does not increase", file=src, where="column t_s")
    bad = np.nonzero(np.abs(t - np.arange(n) * dt) > max(1e-6, 1e-3 * dt))[0]
    if bad.size:
        k = int(bad[0])
        raise BadInput(f"not evenly sampled (t = {t[k]:g}, expected {k * dt:g})", file=src, where=f"row {lines[k]}, column t_s")
    out = Plan(t, np.column_stack([np.array(data[c]) for c in NUMERIC[1:4]]),
               np.column_stack([np.array(data[c]) for c in NUMERIC[4:]]), data["segment"], float(dt))
    for k, end in ((0, "start"), (n - 1, "end")):
        for c in ("psi_deg", "theta_deg"):
            if abs(data[c][k]) > REST_TOL_DEG:
                raise BadInput(f"the plan must {end} in the neutral pose ({c} = {data[c][k]:g})", file=src,
                               where=f"row {lines[k]}, column {c}")
    g = out.gimbal[:, :2]
    if n >= 2 and (np.any(np.abs(g[1] - g[0]) > REST_TOL_DEG) or np.any(np.abs(g[-1] - g[-2]) > REST_TOL_DEG)):
        raise BadInput("the plan must start and end at rest (first/last two samples equal)", file=src)
    if limits is not None:
        if abs(dt - limits.dt) > 1e-6 * limits.dt + 1e-9:
            raise BadInput(f"sampled at {1 / dt:g} Hz, the rig runs at {limits.control_rate_hz:g} Hz", file=src, where="column t_s")
        lo, hi = limits.lower_deg, limits.upper_deg
        for i, c in enumerate(("psi_deg", "theta_deg")):
            col = g[:, i]
            k = int(np.argmax(np.maximum(col - hi[i], lo[i] - col)))
            if col[k] > hi[i] + 1e-9 or col[k] < lo[i] - 1e-9:
                raise BadInput(f"{col[k]:g}° is outside the rig range [{lo[i]:g}, {hi[i]:g}]", file=src,
                               where=f"row {lines[k]}, column {c}")
        v, a, j = checks.finite_differences(g, dt, pad_rest=True)
        for name, arr, lim in (("velocity", v, limits.vmax), ("acceleration", a, limits.amax), ("jerk", j, limits.jmax)):
            ratio = np.abs(arr) / lim
            k, i = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            if ratio[k, i] > 1 + tol:
                row = lines[min(max(k - 3, 0), n - 1)]
                raise BadInput(f"gimbal {name} {ratio[k, i] * lim[i]:.3g} exceeds the rig limit {lim[i]:g}",
                               file=src, where=f"row {row}, column {('psi_deg', 'theta_deg')[i]}")
    return out
