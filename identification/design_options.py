"""What an excitation design is asked for, beyond the ROM, the rig and the time budget: one object."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel
from identification.fisher import DEFAULT_PRIOR, AxisPrior
from identification.path_safety import PopulationSafety
from identification.tour import SETTLE_S

#: default minimum distance between two poses in gimbal space, deg
MIN_SPACING_DEG = 1.5
#: default margin kept from the rig's gimbal range, deg
RANGE_MARGIN_DEG = 1.0
#: how far (deg, per gimbal) the Ipopt refinement may move each pose from its greedy position
TRUST_DEG = 3.0
#: the path between the poses may leave the ROM by at most this (deg; the joint angles along it are
#: checked every 50 ms); beyond it the design pulls the poses in by the excess ...
PATH_ROM_TOL_DEG = 0.05
#: ... and designs again, at most this many times in all
PATH_ROM_ATTEMPTS = 4
#: with a population-safety rule, at most this many designs in all; each failed check shrinks the ROM
#: the sampled patients must stay inside by this much more (deg) when some fresh ones left it
SAFETY_ATTEMPTS = 8
SAFETY_MARGIN_STEP_DEG = 0.5


#: the measurement model ``ankle-ocp design`` assumes: acquire's outward approach (edge-outward rest,
#: the conservative spread of a rig whose spread is not known yet)
DESIGN_ENCODERS = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_START_COUNTS)


@dataclass(frozen=True)
class DesignOptions:
    """Options of :func:`identification.design.design` (see there for what each one means); the
    defaults are ``ankle-ocp design``'s.

    ``encoders``: the measurement model the bound assumes (default :data:`DESIGN_ENCODERS`; None:
    the paper's encoders, uniform); ``prior``/``prior_kind``: the prior population the expected
    bound is taken over (and its deterministic point set); ``rom_on``: ``all`` imposes the ROM for
    every prior point, ``nominal`` for its mean only (and then no population rule); ``safety``: the
    population-safety rule (default the first stage's over the anatomy prior; None: none beyond
    ``rom_on``); ``F0``: information already gathered, per prior point (sequential design).
    """

    encoders: EncoderModel | None = DESIGN_ENCODERS
    prior: AxisPrior = DEFAULT_PRIOR
    prior_kind: str = "cubature+mean"
    settle_s: float = SETTLE_S
    min_spacing_deg: float = MIN_SPACING_DEG
    range_margin_deg: float = RANGE_MARGIN_DEG
    rom_margin_deg: float = 0.0
    refine: bool = True
    F0: np.ndarray | None = field(default=None, compare=False)
    start_deg: tuple[float, float] = (0.0, 0.0)
    max_poses: int = 400
    axis_weights: tuple[float, float] = (1.0, 1.0)
    rom_on: str = "all"
    side: str = "right"
    #: set by ``design`` itself: a left foot designed in the right-foot frame (its route's count-0 rule
    #: and rest signs mirrored with it, :func:`ankle_ocp.encoders.entry_sides`)
    mirrored: bool = False
    safety: PopulationSafety | None = PopulationSafety()

    def __post_init__(self) -> None:
        if self.rom_on == "nominal":         # the ROM for the prior's mean only: no population rule
            object.__setattr__(self, "safety", None)
