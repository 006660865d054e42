"""The stop-and-go tour of an excitation pattern: visiting order and planned times (ruckig moves).

Time per pose = the jerk-limited move(s) to it (:func:`ankle_ocp.moves.move_duration`, whole
control periods) + the settle time; the order is a nearest-neighbour tour from the start improved
by 2-opt on those exact move times, ending back at neutral.
"""
from __future__ import annotations

import numpy as np

from ankle_ocp.encoders import outward_route
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import move_duration

#: default settle time at each pose after the jerk-limited move has ended (servo dead band), s
SETTLE_S = 0.3
#: extra time at the outward approach's pre-pose, s (the two legs plus SETTLE_S already cover
#: hil.acquire's 40 ms steady-reading wait)
PRE_SETTLE_S = 0.0


def _time_matrix(pts: np.ndarray, limits: RigLimits) -> np.ndarray:
    n = len(pts)
    M = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            M[i, j] = M[j, i] = move_duration(pts[i], pts[j], limits, whole_periods=True)
    return M


def order_tour(poses_deg: np.ndarray, limits: RigLimits, start_deg=(0.0, 0.0)) -> np.ndarray:
    """Visiting order of ``poses_deg``: nearest neighbour from ``start`` then 2-opt on ruckig times.

    The tour starts and ends at ``start`` (neutral): returns the permutation of the poses.
    """
    poses = np.asarray(poses_deg, float)
    n = len(poses)
    pts = np.vstack([np.asarray(start_deg, float), poses])
    M = _time_matrix(pts, limits)
    # nearest neighbour
    tour = [0]
    left = set(range(1, n + 1))
    while left:
        j = min(left, key=lambda k: (M[tour[-1], k], k))
        tour.append(j)
        left.remove(j)
    tour.append(0)
    # 2-opt (closed tour through neutral)
    improved = True
    while improved:
        improved = False
        for i in range(1, n):
            for j in range(i + 1, n + 1):
                a, b, c, d = tour[i - 1], tour[i], tour[j], tour[j + 1]
                if M[a, c] + M[b, d] < M[a, b] + M[c, d] - 1e-9:
                    tour[i:j + 1] = tour[i:j + 1][::-1]
                    improved = True
    return np.array(tour[1:-1]) - 1


def schedule(poses_deg: np.ndarray, limits: RigLimits, settle_s: float = SETTLE_S,
             start_deg=(0.0, 0.0), approach: str = "outward", mirrored: bool = False) -> tuple[np.ndarray, float]:
    """Planned arrival time at each pose (s) and the total time including the return to neutral.

    ``approach`` follows ``hil.acquire``: ``outward`` (its default) drives
    :func:`ankle_ocp.encoders.outward_route` (each pose's pre-pose, then the pose on the count grid:
    two moves per pose; ``mirrored`` for a left foot in the right-foot frame); ``direct`` one move.
    """
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    via = outward_route(P, mirrored).reshape(-1, 2, 2) if approach == "outward" else None
    t = 0.0
    prev = np.asarray(start_deg, float)
    arrive = []
    for k, p in enumerate(P):
        if via is not None:
            pre, p = via[k]
            t += (move_duration(prev, pre, limits, whole_periods=True) + PRE_SETTLE_S
                  + move_duration(pre, p, limits, whole_periods=True))
        else:
            t += move_duration(prev, p, limits, whole_periods=True)
        arrive.append(t)
        t += settle_s
        prev = p
    t += move_duration(prev, start_deg, limits, whole_periods=True)
    return np.array(arrive), t
