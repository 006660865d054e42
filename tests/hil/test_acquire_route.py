"""The route the excitation design checks and times (``ankle_ocp.encoders.outward_route``, through
``identification.path_safety.tour_path`` and ``identification.tour.schedule``) is the route
``acquire`` drives: every pose's pre-pose on both gimbals, then the pose on the count grid; and a
left foot designed in the mirrored frame gets the route its rig will drive (docs/safety.md H26)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ankle_ocp.encoders import EncoderModel, outward_route
from ankle_ocp.limits import RigLimits
from hil.acquire import _Placer, acquire
from hil.sim_rig import SimRig
from identification.path_safety import tour_path
from identification.tour import schedule

#: count-0 poses, a gimbal that keeps its count, poses off the count grid
PATTERN = np.array([[3.0, 0.0], [3.1, 2.0], [-4.0, 2.0], [-4.0, -0.1], [0.06, 5.0], [0.0, 0.0]])


def test_the_route_the_design_checks_is_the_route_acquire_drives(monkeypatch):
    went = []
    go = _Placer.go
    monkeypatch.setattr(_Placer, "go", lambda self, target: (went.append(tuple(target)), go(self, target))[1])
    s = acquire(SimRig(realtime=False), PATTERN, None, zero=True, echo=None)
    via = outward_route(PATTERN)
    assert len(via) == 2 * len(PATTERN)
    assert len(went) == len(via) + 1 and np.allclose(went[-1], 0.0)      # then back to neutral
    assert np.allclose(np.array(went[:-1]), via, atol=1e-12), (went, via)
    # the second pose keeps psi's count and still goes to its pre-pose: 1.5 deg nearer neutral
    assert np.allclose(via[2], [3.0 - 1.5, 2.0 - 1.5])
    # count 0 from below, on both gimbals
    assert np.allclose(via[0], [3.0 - 1.5, -1.5]) and np.allclose(via[-2], [-1.5, -1.5])
    # the samples sit in the counts of the route's poses
    assert np.allclose(np.round(np.column_stack([s.psi_deg, s.theta_deg]) / 0.25) * 0.25, via[1::2])
    # and schedule() times those moves: its arrivals come in the order acquire reaches the poses
    arrive, total = schedule(PATTERN, RigLimits(), 0.3)
    assert np.all(np.diff(arrive) > 0) and total > arrive[-1]


def test_a_left_foot_designed_mirrored_gets_its_rigs_route():
    rig_route = outward_route(PATTERN)
    mirrored = outward_route(PATTERN * [1, -1], mirrored=True)
    assert np.allclose(mirrored, rig_route * [1, -1])
    plain = outward_route(PATTERN * [1, -1])                              # the count-0 rule not mirrored
    assert not np.allclose(plain, rig_route * [1, -1])
    lim = RigLimits()
    assert np.allclose(tour_path(PATTERN * [1, -1], lim, every=1, approach="outward", mirrored=True),
                       tour_path(PATTERN, lim, every=1, approach="outward") * [1, -1])
    assert np.allclose(schedule(PATTERN * [1, -1], lim, mirrored=True)[0], schedule(PATTERN, lim)[0])
    # the rest signs the design's information uses, mirrored with the poses
    enc = EncoderModel.paper(rest="edge-outward")
    P3 = np.column_stack([PATTERN, np.zeros(len(PATTERN))])
    rig_signs = enc.rest_signs(P3)
    assert np.allclose(replace(enc, mirrored=True).rest_signs(P3 * [1, -1, 1]), rig_signs * [1, -1])
