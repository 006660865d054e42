"""H55: CasADi from several threads at once (the console's previews and plans, a session's fits)
corrupts the heap unless every entry point holds ``ankle_ocp.concurrency.CASADI_LOCK``. Run in a
child process: without the lock the child dies (``free(): invalid next size``, ``munmap_chunk()``)."""
from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np

from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from trajectories.protocol import Protocol


def _protocol(df: float) -> Protocol:
    return Protocol.from_dict({"rest_s": 1.0, "rom_deg": {"df": 20, "pf": 40, "inv": 30, "ev": 15},
                               "exercise": [{"kind": "dfpf", "df_deg": df, "pf_deg": 20, "reps": 2, "max_speed_dps": 20},
                                            {"kind": "inev", "inv_deg": 10, "ev_deg": 5, "reps": 2, "max_speed_dps": 15}]})


def _plan_in_threads(threads: int = 3, rounds: int = 2) -> dict:
    from trajectories.planner import plan_protocol
    from identification.fit import identify  # noqa: F401 - (imported: the fits' functions exist too)
    out, errors = {}, []

    def work(k: int) -> None:
        try:
            for r in range(rounds):
                out[k, r] = plan_protocol(PatientModel(10.0 + k, 79.0, 42.0, 22.0 - k), _protocol(8 + r + k), RigLimits())
        except Exception as exc:                           # noqa: BLE001 - reported by the parent
            errors.append(repr(exc))
    ts = [threading.Thread(target=work, args=(k,)) for k in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors, errors
    return out


def test_plans_made_in_three_threads_at_once_neither_crash_nor_differ_from_one_at_a_time():
    child = subprocess.run([sys.executable, "-c", "from tests.ankle_ocp.test_concurrency import _plan_in_threads as p; "
                            "r = p(); print(len(r))"], capture_output=True, text=True, timeout=600)
    assert child.returncode == 0 and child.stdout.strip() == "6", (child.returncode, child.stderr[-2000:])
    from trajectories.planner import plan_protocol
    at_once = _plan_in_threads(threads=2, rounds=1)
    for k in range(2):
        alone = plan_protocol(PatientModel(10.0 + k, 79.0, 42.0, 22.0 - k), _protocol(8 + k), RigLimits())
        assert np.array_equal(alone.psi_deg, at_once[k, 0].psi_deg) and alone.duration == at_once[k, 0].duration


def test_the_lock_is_reentrant_and_held_by_the_planner():
    from ankle_ocp.concurrency import CASADI_LOCK
    from trajectories import planner
    held = []
    real = planner.fit_path if hasattr(planner, "fit_path") else None
    if real is not None:
        def watched(*a, **kw):
            held.append(CASADI_LOCK._is_owned())                # noqa: SLF001 - RLock's own check
            return real(*a, **kw)
        planner.fit_path = watched
    try:
        with CASADI_LOCK:
            planner.plan_protocol(PatientModel(10.0, 79.0, 42.0, 22.0), _protocol(8), RigLimits())
    finally:
        if real is not None:
            planner.fit_path = real
    assert held and all(held)
    assert not CASADI_LOCK._is_owned()                             # noqa: SLF001
