"""The console's calls into the stages, in one place, until the typed pipeline
(``ankle_ocp.app.pipeline``, issue 27) is merged: then each function here becomes one call of the
pipeline's ``home``, ``plan`` and ``run`` and this module goes.

Every check of the command line's ``run`` is made here the same way (the plan's binding to its
summary, model and rig limits; the physical model; the envelope over the whole plan before
anything moves; the zero check at connect), by calling the functions ``run`` calls.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ankle_ocp.app.cli_rig import _read_summary, _run_envelope, check_binding, check_envelope
from ankle_ocp.app.workflow import protocol_text
from ankle_ocp.formats.plan import Plan, read_plan, summary_path, write_plan, write_summary
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_physical
from hil import rig as rigs
from hil.executor import RunReport, run_plan
from hil.homing import HomeResult, ZeroStore, home, zero_checked
from hil.stream import Controls
from trajectories.planner import plan_protocol
from trajectories.protocol import Protocol

#: the preview's series are sent at this rate (Hz), not the 100 Hz of the plan
PREVIEW_RATE_HZ = 20.0


@dataclass(frozen=True)
class RigSpec:
    """Which rig the console drives: ``sim``, ``emulator`` or a serial port, and for the simulated
    ones the hidden patient (anatomical axes of ``side``) and back-end options."""

    spec: str
    sim_axes: tuple[float, float, float, float] | None = None
    side: str | None = None
    options: dict = field(default_factory=dict)
    state_dir: str | None = None

    @property
    def simulated(self) -> bool:
        return self.spec in rigs.SIM_SPECS

    @property
    def rig_id(self) -> str:
        return self.spec if self.simulated else f"serial:{self.spec}"

    def open(self):
        kw = dict(self.options)
        if self.simulated and self.side is not None:
            kw["side"] = self.side
        return rigs.open_rig(self.spec, self.sim_axes, **kw)

    def homing(self, confirm: Callable[[str], bool] | None) -> dict:
        """zero_checked's options: a simulated board is new at every connection, so it is homed in
        the motion's own connection (with the operator's confirmation); a real rig must have been homed."""
        if self.simulated:
            return {"home_first": confirm, "forget": True, "hint": "confirm neutral on the page (a new simulated board)"}
        return {"home_first": None, "hint": "home the rig first (Home on the visit page)"}


def preview(model: PatientModel, protocol: Protocol, limits: RigLimits | None = None) -> dict:
    """The plan of ``protocol`` for ``model`` as the page draws it: joint (DF+, INV+) and gimbal
    angles over time at :data:`PREVIEW_RATE_HZ`, the duration and the planner's warnings."""
    limits = limits or RigLimits()
    plan = plan_protocol(model, protocol, limits)
    step = max(1, int(round(limits.control_rate_hz / PREVIEW_RATE_HZ)))
    s_df, s_inv = model.clinical_signs()
    idx = np.r_[np.arange(0, len(plan.t), step), len(plan.t) - 1]
    r = lambda a: [round(float(x), 3) for x in a]      # noqa: E731 - a column to JSON
    return {"duration_s": round(plan.duration, 2), "t": r(plan.t[idx]),
            "df": r(s_df * plan.alpha_deg[idx]), "inv": r(s_inv * plan.beta_deg[idx]),
            "psi": r(plan.psi_deg[idx]), "theta": r(plan.theta_deg[idx]),
            "warnings": list(plan.summary.get("warnings", [])),
            "exercises": [{"label": e["label"], "duration_s": e["duration_s"]} for e in plan.summary["exercises"]]}


def save_protocol(protocol: Protocol, path: Path, header: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".toml.tmp")
    tmp.write_text(protocol_text(protocol, header))
    tmp.replace(path)


def plan_visit(model_path: Path, protocol_path: Path, folder: Path) -> Plan:
    """``ankle-ocp plan MODEL --protocol PROTOCOL --out folder/plan.csv``: the plan, its summary and
    the protocol beside them."""
    model = check_physical(PatientModel.load(model_path), str(model_path))
    protocol = Protocol.load(protocol_path)
    plan = plan_protocol(model, protocol, RigLimits())
    plan.summary["model"] = model_path.name
    plan.summary["rig"] = "built-in defaults"
    write_plan(plan, folder / "plan.csv")
    write_summary(plan, summary_path(folder / "plan.csv"))
    (folder / "protocol.toml").write_text(protocol_path.read_text())
    return plan


def home_rig(rig: RigSpec, confirm: Callable[[str], bool], *, jog: Sequence[float] | None = None,
             echo: Callable[[str], None] | None = None) -> HomeResult:
    """``ankle-ocp home``: the procedure of :func:`hil.homing.home` (the operator's confirmation
    asked through ``confirm``)."""
    r = rig.open()
    try:
        return home(r, ZeroStore(rig.state_dir), rig.rig_id, confirm, jog=jog, forget=rig.simulated,
                    hint="Home on the visit page", echo=echo)
    finally:
        r.close()


def run_visit(rig: RigSpec, plan_path: Path, model_path: Path, log_path: Path, *, controls: Controls,
              confirm: Callable[[str], bool], echo: Callable[[str], None] | None = None) -> RunReport:
    """``ankle-ocp run PLAN --model MODEL --log LOG`` with the console's controls: the same checks
    before anything moves, then :func:`hil.executor.run_plan`."""
    limits = RigLimits()
    plan = read_plan(plan_path, limits)
    summary = _read_summary(plan_path)
    model = check_physical(PatientModel.load(model_path), str(model_path))
    check_binding(plan_path, plan, summary, limits, model, str(model_path), "the built-in limits")
    envelope = _run_envelope(model, summary, model.side)
    check_envelope(envelope, plan.psi_deg, plan.theta_deg, plan.t, str(plan_path), "plan t")
    r = rig.open()
    with zero_checked(r, ZeroStore(rig.state_dir), rig.rig_id, "run", echo=echo, **rig.homing(confirm)):
        return run_plan(r, plan, limits, log_path, model=model, envelope=envelope, zero=False,
                        comments=[f"model {model_path.name}", "driven from the console"], echo=echo,
                        plan_source=plan_path.name, controls=controls)
