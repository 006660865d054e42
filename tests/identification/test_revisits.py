"""A revisited pose is not a new independent sample on a rig: the servo comes back to rest where it
rested before, so the readings (and their errors) repeat. The bound and identify's reported
uncertainty count such a pose once (the measurements: docs/notes/design-bound.md)."""
from __future__ import annotations

import numpy as np

from hil.acquire import acquire
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import paper_pattern
from hil.sim_rig import SimRig
from identification.fisher import crb
from identification.fit import identify
from identification.information import repeat_groups

AXES = (12.0, 75.0, 38.0, 26.0)


def test_repeat_groups_are_identical_gimbal_readings_within_one_acquisition():
    r = np.array([[1.0, 2.0, 0.3], [1.0, 2.0, 0.4], [1.25, 2.0, 0.3], [1.0, 2.0, 0.3]])
    g = repeat_groups(r)
    assert g[0] == g[1] == g[3] != g[2]
    g2 = repeat_groups(r, acquisition=np.array([0, 0, 0, 1]))       # another session: its own rest
    assert g2[0] == g2[1] != g2[3]


def test_bound_of_a_repeated_pattern_on_a_rig_is_that_of_one_pass():
    edge = EncoderModel.paper(rest="edge-outward")
    once, twice = paper_pattern(), np.vstack([paper_pattern(), paper_pattern()[::-1]])
    b1, b2 = crb(AXES, once, edge), crb(AXES, twice, edge)
    assert np.isclose(b1.ttj_sd_deg, b2.ttj_sd_deg, rtol=1e-9) and np.isclose(b1.stj_sd_deg, b2.stj_sd_deg, rtol=1e-9)
    # uniform quantisation (a fresh rest on every visit) still counts both visits: √2 smaller
    u1, u2 = crb(AXES, once), crb(AXES, twice)
    assert np.isclose(u1.ttj_sd_deg / u2.ttj_sd_deg, np.sqrt(2), rtol=1e-6)


def test_identify_counts_a_revisited_pose_once():
    once, twice = paper_pattern(), np.vstack([paper_pattern(), paper_pattern()[::-1]])
    sd = {}
    for name, pat in (("once", once), ("twice", twice)):
        s = acquire(SimRig(sim_axes=AXES, realtime=False, seed=3), pat, None, echo=None)
        res = identify(s)
        sd[name] = res.sd_deg
        if name == "twice":
            assert res.model.extra["fit"]["revisits"]["poses"] == 16
            assert res.model.extra["fit"]["revisits"]["samples"] == 32
    # the second pass re-reads the first: the reported sd stays about that of one pass, it does
    # not shrink by √2 (0.71) as for independent samples
    for ax in ("ttj", "stj"):
        assert 0.8 < sd["twice"][ax] / sd["once"][ax] < 1.25, sd
