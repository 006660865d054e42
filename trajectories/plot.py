"""``--plot FILE.png``: joint angles (clinical) and gimbal angles / velocities over time, limits drawn."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_plan(plan, path: str | Path, model=None, rom=None) -> None:
    import matplotlib  # local import: matplotlib is heavy, loaded only to draw
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local import: matplotlib is heavy, loaded only to draw

    L = plan.limits
    t = plan.t
    fig, axes = plt.subplots(3, 1, figsize=(12, 9), sharex=True)
    ax = axes[0]
    if model is not None:
        s_df, s_inv = model.clinical_signs()
        ax.plot(t, s_df * plan.joint[:, 0], label="dorsiflexion (+) / plantarflexion (−)")
        ax.plot(t, s_inv * plan.joint[:, 1], label="inversion (+) / eversion (−)")
    else:
        ax.plot(t, plan.joint[:, 0], label="α (TTJ)")
        ax.plot(t, plan.joint[:, 1], label="β (STJ)")
    if rom is not None:
        for v, c, name in ((rom.df, "C0", "ROM df"), (-rom.pf, "C0", "ROM pf"), (rom.inv, "C1", "ROM inv"), (-rom.ev, "C1", "ROM ev")):
            ax.axhline(v, color=c, ls=":", lw=0.8)
    ax.set_ylabel("joint angle, °")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)

    ax = axes[1]
    for i, (name, c) in enumerate((("ψ outer", "C2"), ("θ inner", "C3"))):
        ax.plot(t, plan.gimbal[:, i], color=c, label=name)
        lo, hi = L.range_deg[i]
        ax.axhline(lo, color=c, ls="--", lw=0.8)
        ax.axhline(hi, color=c, ls="--", lw=0.8)
    ax.plot(t, plan.gimbal[:, 2], color="C4", lw=0.8, label="φ platform yaw (passive)")
    ax.set_ylabel("gimbal angle, °")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)

    ax = axes[2]
    dt = L.dt
    v = np.gradient(plan.gimbal[:, :2], dt, axis=0)
    for i, (name, c) in enumerate((("ψ̇ outer", "C2"), ("θ̇ inner", "C3"))):
        ax.plot(t, v[:, i], color=c, label=name)
        ax.axhline(L.max_velocity_dps[i], color=c, ls="--", lw=0.8)
        ax.axhline(-L.max_velocity_dps[i], color=c, ls="--", lw=0.8)
    ax.set_ylabel("gimbal velocity, °/s")
    ax.set_xlabel("time, s")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(f"therapy plan: {plan.duration:.1f} s at {L.control_rate_hz:g} Hz (dashed: rig limits, dotted: ROM)")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
