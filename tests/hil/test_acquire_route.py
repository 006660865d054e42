"""The route the excitation design checks (``ankle_ocp.encoders.outward_route``, through
``identification.path_safety.tour_path``) is the route ``acquire`` drives: poses on the count grid,
each entered from its declared side via its pre-pose unless a gimbal is already there; and a left
foot designed in the mirrored frame gets the route its rig will drive (docs/safety.md H26)."""
from __future__ import annotations

import numpy as np

from ankle_ocp.encoders import outward_route
from ankle_ocp.limits import RigLimits
from hil.acquire import _Placer, acquire
from hil.sim_rig import SimRig
from identification.path_safety import tour_path

#: count-0 poses, a gimbal that keeps its count, poses off the count grid
PATTERN = np.array([[3.0, 0.0], [3.1, 2.0], [-4.0, 2.0], [-4.0, -0.1], [0.06, 5.0], [0.0, 0.0]])


def test_the_route_the_design_checks_is_the_route_acquire_drives(monkeypatch):
    went = []
    go = _Placer.go
    monkeypatch.setattr(_Placer, "go", lambda self, target: (went.append(tuple(target)), go(self, target))[1])
    acquire(SimRig(realtime=False), PATTERN, None, zero=True, echo=None)
    via, pose_of = outward_route(PATTERN)
    assert len(went) == len(via) + 1 and np.allclose(went[-1], 0.0)      # then back to neutral
    assert np.allclose(np.array(went[:-1]), via, atol=1e-12), (went, via)
    assert list(pose_of) == sorted(pose_of) and set(pose_of) == set(range(len(PATTERN)))
    # the second pose keeps psi's count: only theta went to a pre-pose
    assert sum(1 for k in pose_of if k == 1) == 2 and np.isclose(via[list(pose_of).index(1)][0], 3.0)


def test_a_left_foot_designed_mirrored_gets_its_rigs_route():
    rig_route, _ = outward_route(PATTERN)
    mirrored, _ = outward_route(PATTERN * [1, -1], mirrored=True)
    assert np.allclose(mirrored, rig_route * [1, -1])
    plain, _ = outward_route(PATTERN * [1, -1])                           # the count-0 rule not mirrored
    assert not np.allclose(plain, rig_route * [1, -1])
    lim = RigLimits()
    assert np.allclose(tour_path(PATTERN * [1, -1], lim, every=1, approach="outward", mirrored=True),
                       tour_path(PATTERN, lim, every=1, approach="outward") * [1, -1])
