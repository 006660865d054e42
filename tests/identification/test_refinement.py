"""The refinement rule: a refit's change of each axis against the cone of the change, both
estimates' cones combined (C_previous + C_refined), whether the data are nested, shared or
independent; the relation from the files each model lists."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp import kinematics as kin
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from identification import information as info
from identification.refinement import DataRelation, RefinementVerdict, data_relation, refinement

AXES = (12.0, 75.0, 38.0, 26.0)
#: an axis covariance (deg², θz θy φz φy) of the shape a session gives, scaled in each case
SHAPE = np.diag([1.0, 0.5, 2.0, 1.0])


def _cone(model: PatientModel, cov_deg2: np.ndarray, sl: slice) -> float:
    axis = model.ttj_axis_rig() if sl.start == 0 else model.stj_axis_rig()
    return info.axis_uncertainty(tuple(kin.angles_from_axis(axis)), np.radians(np.radians(cov_deg2[sl, sl]))).ci95_deg


def model(axes, cov_deg2: np.ndarray, data: list[str] | None = None) -> PatientModel:
    """A right-foot model with this covariance, its cones those of the covariance, fitted to ``data``."""
    bare = PatientModel(*axes)
    extra = {"covariance_axes_deg2": cov_deg2.tolist()}
    if data is not None:
        extra["data"] = [{"source": f"{k}.csv", "sha256": k} for k in data]
    return PatientModel(*axes, ttj_ci95_deg=_cone(bare, cov_deg2, slice(0, 2)),
                        stj_ci95_deg=_cone(bare, cov_deg2, slice(2, 4)), extra=extra)


def shifted(by_cones: float, cov_deg2: np.ndarray) -> tuple:
    """The axes with the STJ moved by ``by_cones`` of its cone under ``cov_deg2`` (along φz)."""
    base = model(AXES, cov_deg2)
    one = PatientModel(AXES[0], AXES[1], AXES[2] + 1.0, AXES[3])
    per_deg = axis_angle_between_deg(base.stj_axis(), one.stj_axis())
    return AXES[0], AXES[1], AXES[2] + by_cones * base.stj_ci95_deg / per_deg, AXES[3]


@pytest.mark.parametrize("off, narrower", [(0.8, 0.7), (1.3, 0.95)])
def test_a_refit_that_moves_towards_the_truth_is_accepted(off, narrower):
    """Nested data, the previous estimate ``off`` of its cone from the truth, the refit at the truth
    with cones ``narrower`` than the previous: C_previous - C_refined (the efficient-fit cone of the
    change) would flag both, the previous cone alone the second (a run that adds little, benchmark
    draw12); the combined cones hold them."""
    c0 = 0.01 * SHAPE
    c1 = narrower ** 2 * c0
    previous, refined = model(shifted(off, c0), c0), model(AXES, c1)
    r = refinement(previous, refined, DataRelation.NESTED)
    stj = {c.axis: c for c in r.changes}["stj"]
    assert stj.moved_deg == pytest.approx(off * previous.stj_ci95_deg, rel=0.02)
    assert stj.moved_deg > _cone(previous, c0 - c1, slice(2, 4))
    assert r.verdict is RefinementVerdict.ACCEPTED and r.nested and stj.within
    assert stj.allowed_deg == pytest.approx(_cone(previous, c0 + c1, slice(2, 4)), rel=1e-6)


def test_a_second_runs_refit_is_judged_against_both_cones():
    """The sessions and another run against the sessions and the first run (shared data): a change
    of 1.2 previous cones with equal cones is within the combined ones (1.41), not within the
    previous one alone."""
    c = 0.01 * SHAPE
    previous, refined = model(AXES, c, ["s1", "s2", "run1"]), model(shifted(1.2, c), c, ["s1", "s2", "run2"])
    relation = data_relation(previous, refined.extra["data"])
    assert relation is DataRelation.SHARED
    r = refinement(previous, refined, relation)
    stj = {c.axis: c for c in r.changes}["stj"]
    assert stj.allowed_deg == pytest.approx(np.sqrt(2) * previous.stj_ci95_deg, rel=0.02)
    assert r.verdict is RefinementVerdict.ACCEPTED and not r.nested
    assert stj.moved_deg > previous.stj_ci95_deg      # judged as nested before: C0 - C1 = 0, so the refit's cone


@pytest.mark.parametrize("relation", list(DataRelation))
def test_axes_that_moved_beyond_the_cones_are_flagged_whatever_the_data(relation):
    c = 0.01 * SHAPE
    r = refinement(model(AXES, c), model(shifted(3.0, c), 0.5 * c), relation)
    assert r.verdict is RefinementVerdict.DISAGREES and r.disagrees and r.data is relation
    assert r.to_dict()["data"] == relation.value


def test_the_relation_of_the_data_comes_from_the_acquisitions_each_model_lists():
    c = 0.01 * SHAPE
    prev = model(AXES, c, ["s1", "run1"])
    assert data_relation(prev, [{"source": "x", "sha256": k} for k in ("s1", "run1", "run2")]) is DataRelation.NESTED
    assert data_relation(prev, [{"source": "x", "sha256": k} for k in ("s1", "run2")]) is DataRelation.SHARED
    assert data_relation(prev, [{"source": "x", "sha256": "run2"}]) is DataRelation.INDEPENDENT
    assert data_relation(model(AXES, c), [{"source": "x", "sha256": "s1"}]) is DataRelation.SHARED   # not listed
    assert data_relation(prev, None) is DataRelation.SHARED
