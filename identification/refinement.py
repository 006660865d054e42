"""Does a refit with more data (a therapy run's log, another session) agree with the model it refines?

:func:`refinement` holds the change of each axis against the 95 % cone that change should stay
inside if both fits are right, and returns a typed :class:`Refinement`: accepted (consistent and
no wider: the patient's next model), disagrees (an axis moved beyond that cone: the data disagree
with the model, for the clinician to see) or not better (consistent, but a cone got wider: keep the
previous model). The record stores the verdict; nothing decides on its wording.

The cone of the change is that of C_previous + C_refined, both estimates' cones combined: exact
for fits of independent data, and a bound for fits that share data (nested: the refit's data
include the previous model's; or a second run's refit, the sessions again with another run),
whose errors the shared data correlate positively. The narrower C_previous - C_refined holds only
for one efficient estimator on nested data, which these fits are not (sandwich covariances, each
refit estimating the rest offsets and lag again): it flagged refits that moved towards the truth.
How the data relate (:class:`DataRelation`, from the sha256 of the files each model lists,
:func:`data_relation`) is part of the verdict.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import kinematics as kin
from ankle_ocp.errors import BadInput
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from identification import information as info


class DataRelation(str, Enum):
    """How the refit's data relate to the previous model's."""

    NESTED = "nested"              #: the refit's data include every acquisition of the previous model
    SHARED = "shared"              #: some of them, or not known (a model that does not list its data)
    INDEPENDENT = "independent"    #: none of them


def data_relation(previous: PatientModel, data: list[dict] | None) -> DataRelation:
    """The relation of ``data`` (the refit's acquisitions, each ``{"source", "sha256"}``) to the
    acquisitions ``previous`` lists in its ``data`` (unknown on either side: shared)."""
    before = {d.get("sha256") for d in previous.extra.get("data") or []} - {None}
    now = {d.get("sha256") for d in data or []} - {None}
    if not before or not now or len(now) < len(data or []):
        return DataRelation.SHARED
    if before <= now:
        return DataRelation.NESTED
    return DataRelation.INDEPENDENT if before.isdisjoint(now) else DataRelation.SHARED


class RefinementVerdict(str, Enum):
    """What a refinement means for the patient's model."""

    ACCEPTED = "accepted"          #: consistent with the model it refines and better: the next model
    DISAGREES = "disagrees"        #: an axis moved beyond its cone: the data disagree with the model
    NOT_BETTER = "not better"      #: consistent, but its cones are not narrower: keep the previous model


@dataclass(frozen=True)
class AxisChange:
    axis: str                  #: "ttj" or "stj"
    moved_deg: float           #: angle between the previous and the refined axis
    allowed_deg: float         #: 95 % radius of that change if the data agree with the previous model
    previous_cone_deg: float
    cone_deg: float

    @property
    def within(self) -> bool:
        return self.moved_deg <= self.allowed_deg


@dataclass(frozen=True)
class Refinement:
    """The typed result of refining a model with more data (:func:`refinement`)."""

    verdict: RefinementVerdict
    changes: tuple[AxisChange, ...]
    data: DataRelation         #: how the refit's data relate to the previous model's

    @property
    def nested(self) -> bool:
        """The refit's data include the previous model's."""
        return self.data is DataRelation.NESTED

    @property
    def accepted(self) -> bool:
        return self.verdict is RefinementVerdict.ACCEPTED

    @property
    def disagrees(self) -> bool:
        return self.verdict is RefinementVerdict.DISAGREES

    def to_dict(self) -> dict:
        return {"verdict": self.verdict.value, "accepted": self.accepted, "disagrees": self.disagrees,
                "nested": self.nested, "data": self.data.value,
                "axes": {c.axis: {**{k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(c).items()
                                     if k != "axis"}, "within": c.within} for c in self.changes},
                "rule": "an axis that moved by more than the 95 % radius of the change expected when the data agree "
                        "with the previous model (covariance C_previous + C_refined: exact for independent data, a "
                        "bound for data shared or nested) disagrees; else accepted when both cones are no wider "
                        "than before"}


def _rig_cov(model: PatientModel) -> np.ndarray | None:
    cov = model.extra.get("covariance_axes_deg2")
    return None if cov is None else np.radians(np.radians(np.asarray(cov, float)))


@casadi_serial
def refinement(previous: PatientModel, refined: PatientModel,
               data: DataRelation = DataRelation.NESTED) -> Refinement:
    """Is ``refined`` (a fit whose data relate to those of ``previous`` as ``data`` says) consistent
    with ``previous``, and better? Each axis' change is held against the 95 % cone of C_previous +
    C_refined (module docstring)."""
    if previous.side != refined.side:
        raise BadInput(f"the previous model is of the {previous.side} foot, the refined one of the {refined.side} foot",
                       where="--previous")
    c0, c1 = _rig_cov(previous), _rig_cov(refined)
    changes = []
    for key, sl, u0, u1, cone0, cone1 in (
            ("ttj", slice(0, 2), previous.ttj_axis_rig(), refined.ttj_axis_rig(), previous.ttj_ci95_deg,
             refined.ttj_ci95_deg),
            ("stj", slice(2, 4), previous.stj_axis_rig(), refined.stj_axis_rig(), previous.stj_ci95_deg,
             refined.stj_ci95_deg)):
        moved = axis_angle_between_deg(u0, u1)
        allowed = math.hypot(cone0 or math.inf, cone1 or 0.0)     # without covariances: the cones combined
        if c0 is not None and c1 is not None:
            d = c0[sl, sl] + c1[sl, sl]
            if np.all(np.linalg.eigvalsh(0.5 * (d + d.T)) > 0):
                allowed = info.axis_uncertainty(tuple(kin.angles_from_axis(u0)), d).ci95_deg
        changes.append(AxisChange(key, float(moved), float(allowed), float(cone0 or math.nan), float(cone1 or math.nan)))
    if not all(c.within for c in changes):
        verdict = RefinementVerdict.DISAGREES
    elif all(c.cone_deg <= c.previous_cone_deg * (1 + 1e-9) for c in changes):
        verdict = RefinementVerdict.ACCEPTED
    else:
        verdict = RefinementVerdict.NOT_BETTER
    return Refinement(verdict, tuple(changes), data)
