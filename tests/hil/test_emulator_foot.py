"""The emulator's foot (``ankle_emu --foot-rom``): the twin's passive moment beyond the ROM, on the
gimbals through the chain and the worm gears, and the real firmware driving against it: with the
host's envelope off, a pose far past the ROM is stopped by the firmware's current limit (back-off,
then overload) with the foot under 2 degrees past its ROM, and ``acquire`` exits 3 (hazards H14
and H30 of docs/safety.md)."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ankle_ocp.formats.session import read_session
from ankle_ocp.model import PatientModel, rig_axes
from ankle_ocp.rom import Rom
from hil import rig as rigs
from hil.acquire import acquire
from hil.base import DEFAULT_SIM_AXES, RigError
from hil.emulator_rig import EmulatorRig
from hil.executor import RunAborted
from hil.sim_rig import SimRig
from hil.twin.plant import Plant
from tests.conftest import run_cli
from tests.helpers import track_truth

ROM = Rom(20.0, 50.0, 35.0, 15.0)                 #: the protocol's default ROM, as the hidden foot's own
PATTERN = ((5.0, 5.0), (0.0, -5.0), (0.0, -20.0), (3.0, 3.0))   #: the third: EV 29 deg, 14 past EV 15


@pytest.mark.parametrize("axes, side, start", [
    (DEFAULT_SIM_AXES, "right", (0.0, -12.0)),     # eversion only
    (DEFAULT_SIM_AXES, "right", (15.0, 9.0)),      # past dorsiflexion
    (DEFAULT_SIM_AXES, "right", (-18.0, -10.0)),   # far past eversion, both gimbals loaded
    ((12.0, 75.0, 38.0, 26.0), "left", (14.0, -6.0)),
    ((12.0, 75.0, 38.0, 26.0), "left", (-5.0, 10.0)),
])
def test_the_emulators_foot_resists_as_the_twins(emulator_built, axes, side, start):
    """Standing still past the ROM (``--start-deg``): the joints, the ROM's joint limits (clinical
    signs of either foot), the passive moments and their torque on the gimbals are the twin's."""
    twin = Plant(PatientModel(*axes, side=side), (1440, 1440, 4096), start_deg=start, foot_rom=ROM)
    rig = EmulatorRig(sim_axes=rig_axes(axes, side), start_deg=start, foot_rom=ROM, side=side)
    try:
        rig.start()
        t = rig.truth()
        box = rig._ctl("info", "INFO").split("foot_box=")[1]
    finally:
        rig.close()
    assert [float(x) for x in box.split(",")] == [v for lim in twin._box for v in lim]
    emu = [t["alpha"], t["beta"], t["m_alpha"], t["m_beta"], t["load_psi"], t["load_theta"]]
    ref = [twin.pose.alpha_deg, twin.pose.beta_deg, *twin.moment_nm, *twin.load_nm]
    assert max(abs(x) for x in ref[2:]) > 4.0                    # a case past the ROM, loaded
    assert emu == pytest.approx(ref, rel=2e-4, abs=2e-4), (emu, ref)


class _Watch:
    """The truth of every emulator the factory makes, every ``every_s`` of wall time, from a thread,
    until the emulator closes."""

    def __init__(self, every_s: float = 0.005):
        self.every_s, self.seen, self.rigs = every_s, [], []
        self._open = rigs.open_rig
        self._threads: list[threading.Thread] = []

    def factory(self, spec, sim_axes=None, **kw):
        rig = self._open(spec, sim_axes, **kw)
        rig.start()
        self.rigs.append(rig)
        th = threading.Thread(target=self._poll, args=(rig,), daemon=True)
        th.start()
        self._threads.append(th)
        return rig

    def _poll(self, rig: EmulatorRig) -> None:
        while True:
            time.sleep(self.every_s)
            try:
                self.seen.append(rig.truth())
            except RigError:                               # closed
                return

    def join(self) -> None:
        for th in self._threads:
            th.join(timeout=5.0)


def _figures(seen: list[dict]) -> tuple[float, float, float]:
    """The largest eversion (deg; β < 0 is eversion for this foot), passive moment and torque on
    the θ gimbal (N m) seen."""
    return (max(-t["beta"] for t in seen), max(abs(t["m_beta"]) for t in seen),
            max(abs(t["load_theta"]) for t in seen))


@pytest.mark.trips
def test_past_the_rom_the_real_firmware_backs_off_at_the_current_limit_and_acquire_exits_3(emulator_built, tmp_path,
                                                                                           capsys, monkeypatch):
    """``acquire --no-envelope --rig emulator --sim-rom``: only the firmware and the foot remain;
    the current limit (through simavr's ADC) stops it. The same acquisition on the twin gives the
    figures to compare with."""
    watch = _Watch()
    monkeypatch.setattr(rigs, "open_rig", watch.factory)
    pat = tmp_path / "pattern.csv"
    pat.write_text("psi_deg,theta_deg\n" + "".join(f"{p:g},{q:g}\n" for p, q in PATTERN))
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "emulator", "--home", "--confirm",
                          "--sim-rom", ROM.text(), "--pattern", pat, "--out", out], capsys)
    watch.join()
    assert rc == 3 and len(err.strip().splitlines()) == 1 and "backed off the theta gimbal" in err, err
    s = read_session(out)                                  # the two samples before it, kept
    assert s.n == 2 and s.header.stopped and "backed off the theta gimbal" in s.header.stopped
    assert any(f"foot ROM {ROM.text()}" in c for c in s.comments)
    assert np.allclose(s.theta_deg, [5.0, -5.0], atol=0.25)
    ev, moment, load = _figures(watch.seen)
    k_peak = int(np.argmax([-t["beta"] for t in watch.seen]))
    # the back-off: the first instant after the peak that the θ motor drives away from the foot (β up)
    k_back = next(k for k in range(k_peak, len(watch.seen)) if watch.seen[k]["duty_theta"] > 0.05)
    # where the firmware's back-off ended: the motors off, 5 samples (25 ms) at duty 0 running, not one
    # sample of the servo's duty crossing 0 while it backs off
    off = [k for k in range(k_back, len(watch.seen) - 4) if all(watch.seen[j]["duty_theta"] == 0.0 for j in range(k, k + 5))]
    unloaded = watch.seen[off[0]] if off else watch.seen[-1]
    last = watch.seen[-1]                                  # then cleared in the homing state and parked
    assert "overload_theta cleared in the homing state (the foot relieved), then slowly back to neutral" in \
        out.read_text() and "back at neutral" in err, err
    assert abs(last["beta"]) < 0.5 and abs(last["alpha"]) < 0.5 and last["m_beta"] == 0.0

    twin = SimRig(realtime=False, foot_rom=ROM)
    tseen = track_truth(twin)
    with pytest.raises(RunAborted, match="backed off the theta gimbal"):
        acquire(twin, np.array(PATTERN), None, echo=None)
    t_ev, t_moment, t_load = _figures(tseen)
    print(f"\n[foot] EV 29 deg commanded against a ROM of EV {ROM.ev:g}, host envelope off, current limit 0.8 A:"
          f"\n  emulator (real firmware): EV {ev:.2f} deg ({ev - ROM.ev:.2f} past), passive moment {moment:.2f} N m, "
          f"{load:.2f} N m on the theta gimbal; backed off to EV {-unloaded['beta']:.2f} deg, "
          f"{abs(unloaded['m_beta']):.2f} N m; at the end EV {-last['beta']:.2f} deg, {last['m_beta']:.2f} N m; {err.strip()}"
          f"\n  twin:                     EV {t_ev:.2f} deg ({t_ev - ROM.ev:.2f} past), passive moment {t_moment:.2f} N m, "
          f"{t_load:.2f} N m on the theta gimbal")
    assert last["duty_theta"] == 0.0 and last["duty_psi"] == 0.0 and last["i_theta"] == 0.0
    assert ROM.ev + 0.5 < ev < ROM.ev + 2.0 and 1.0 < moment < 6.0
    assert abs(unloaded["m_beta"]) < 0.2 * moment          # the back-off unloads the foot
    assert abs(ev - t_ev) < 1.0 and abs(moment - t_moment) < 0.5 * t_moment


@pytest.mark.trips
def test_a_run_past_the_foots_rom_on_the_real_firmware_stops_exit_3(emulator_built, plan_files, tmp_path, capsys,
                                                                    monkeypatch):
    """``run``: the plan takes the foot to PF 10 deg (planned for a ROM of PF 50, so the host's
    envelope lets it pass); this foot's own ROM ends at PF 4. Whatever comes first, the host's
    tracking check or the firmware's back-off at its current limit, stops it softly, exit 3, with
    the log kept."""
    plan_path, _ = plan_files
    watch = _Watch()
    monkeypatch.setattr(rigs, "open_rig", watch.factory)
    log = tmp_path / "log.csv"
    rc, _, err = run_cli(["run", plan_path, "--rig", "emulator", "--home", "--confirm", "--sim-rom", "20,4,35,15",
                          "--log", log], capsys)
    watch.join()
    pf = max(t["alpha"] for t in watch.seen)              # PF = +α for this foot (s_df = -1)
    moment = max(abs(t["m_alpha"]) for t in watch.seen)
    last = watch.seen[-1]
    said = [ln[2:] for ln in log.read_text().splitlines() if ln.startswith(("# after the stop", "# faults latched"))]
    print(f"\n[foot] run to PF 10 deg against a foot ROM of PF 4 (real firmware): peak PF {pf:.2f} deg "
          f"({pf - 4.0:.2f} past), passive moment {moment:.2f} N m; at the end PF {last['alpha']:.2f} deg, "
          f"{last['m_alpha']:.2f} N m; {err.strip()}; log: {'; '.join(said)}")
    assert rc == 3 and len(err.strip().splitlines()) == 1 and ("tracking" in err or "backed off" in err), err
    assert "stopped" in log.read_text() and said
    assert 4.0 < pf < 7.0 and last["duty_psi"] == last["duty_theta"] == 0.0
    if "overload" in " ".join(said):                      # backed off: cleared and parked, the foot relieved
        assert "back to neutral" in " ".join(said) and last["m_alpha"] == 0.0 and abs(last["alpha"]) < 0.5, said
