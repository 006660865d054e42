"""The firmware's constants, read from its C sources, against every Python copy of them.

The twin (hil/twin/firmware.py, hil/twin/plant.py: motor, worm gear, the foot), the host's defaults (hil/base.FirmwareInfo,
hil/serial_rig), the wire protocol (hil/protocol.py) and the fault flags (ankle_ocp/faults.py)
restate what hil/firmware and hil/emulator define. Each test parses the C text and fails when a
value differs, or when the C side gains a constant that has no Python counterpart here.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from ankle_ocp import faults
from hil import protocol as P
from hil.base import DEFAULT_SIM_AXES, FirmwareInfo
from hil.serial_rig import DEFAULT_BAUD
from hil.twin import firmware as F
from hil.twin import plant

ROOT = Path(__file__).resolve().parents[2]
CONFIG_H = ROOT / "hil/firmware/ankle_rig/config.h"
SKETCH = ROOT / "hil/firmware/ankle_rig/ankle_rig.ino"
HILPROTO_H = ROOT / "hil/firmware/ankle_rig/hilproto.h"
EMULATOR = ROOT / "hil/emulator/ankle_emu.c"
PROTOCOL_MD = ROOT / "hil/PROTOCOL.md"

_NUMBER = re.compile(r"^[-+*/(). 0-9eExXa-fA-F]+$")


def c_value(text: str) -> int | float:
    """A C constant expression of numbers (suffixes U, L, f dropped), evaluated."""
    expr = re.sub(r"/\*.*?\*/", "", text).strip()
    expr = re.sub(r"(?<![xX0-9a-fA-F])(\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)[uUlLfF]+\b", r"\1", expr)
    expr = re.sub(r"\b(0[xX][0-9a-fA-F]+)[uUlL]+\b", r"\1", expr)
    assert _NUMBER.match(expr), f"not a plain number expression: {text!r}"
    return eval(expr, {"__builtins__": {}})  # noqa: S307 - digits and operators only (checked above)


def c_defines(path: Path, prefix: str = "") -> dict[str, int | float]:
    """``#define NAME value`` lines of a C file (names starting with ``prefix``; valued ones only)."""
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\s*#define\s+(\w+)\s+(.+)$", line)
        if m and m.group(1).startswith(prefix):
            value = re.sub(r"/\*.*?(\*/|$)", "", m.group(2)).strip()
            try:
                out[m.group(1)] = c_value(value)
            except AssertionError:          # a macro of names (e.g. HP_MAX_ENCODED - 1), an include guard
                pass
    return out


def test_every_config_h_constant_has_the_twins_value():
    c = c_defines(CONFIG_H)
    major, minor, patch = (int(x) for x in F.FIRMWARE_VERSION.split("-")[0].split("."))
    python = {
        "FW_VERSION_MAJOR": major, "FW_VERSION_MINOR": minor, "FW_VERSION_PATCH": patch,
        "HOST_BAUD": DEFAULT_BAUD,
        "CPR_PSI": F.CPR[0], "CPR_THETA": F.CPR[1], "CPR_PHI": F.CPR[2],
        "CONTROL_RATE_HZ": F.CONTROL_RATE_HZ, "SETPOINT_RATE_HZ": F.SETPOINT_RATE_HZ,
        "TELEMETRY_RATE_HZ": F.TELEMETRY_RATE_HZ, "TELEMETRY_MIN_HZ": F.TELEMETRY_MIN_HZ,
        "TELEMETRY_MAX_HZ": F.TELEMETRY_MAX_HZ, "SETPOINT_MAX_MS": F.SETPOINT_MAX_MS,
        "MAX_ABS_CDEG": F.MAX_ABS_CDEG,
        "LIMIT_MIN_COUNTS": F.LIMIT_MIN_COUNTS, "LIMIT_MAX_COUNTS": F.LIMIT_MAX_COUNTS,
        "HARD_LIMIT_COUNTS": F.HARD_LIMIT_COUNTS, "VMAX_COUNTS_S": F.VMAX_COUNTS_S,
        "AMAX_COUNTS_S2": F.AMAX_COUNTS_S2, "CATCHUP_GAIN_PCT": F.CATCHUP_GAIN_PCT,
        "CATCHUP_FLOOR_COUNTS_S": F.CATCHUP_FLOOR_COUNTS_S, "BOUNDS_TOL_COUNTS": F.BOUNDS_TOL_COUNTS,
        "WATCHDOG_MS": F.WATCHDOG_MS, "STALL_DUTY": F.STALL_DUTY, "STALL_MS": F.STALL_MS,
        "PID_KP": F.PID_KP, "PID_KI": F.PID_KI, "PID_KD": F.PID_KD, "PID_KFF": F.PID_KFF,
        "PID_I_LIMIT": F.PID_I_LIMIT, "DUTY_MAX": F.DUTY_MAX, "VEL_FILTER": F.VEL_FILTER,
        "IN_POSITION_COUNTS": F.IN_POSITION_COUNTS,
        "SENSE_MA_PER_LSB": F.SENSE_MA_PER_LSB, "CURRENT_CEILING_MA": F.CURRENT_CEILING_MA,
        "CURRENT_DUTY_MIN": F.CURRENT_DUTY_MIN, "CURRENT_FILTER_SHIFT": F.CURRENT_FILTER_SHIFT,
        "CAP_DOWN": F.CAP_DOWN, "CAP_UP": F.CAP_UP, "OVERLOAD_MS": F.OVERLOAD_MS,
        "BRAKE_FROM_16THS": F.BRAKE_FROM_16THS, "BRAKE_SLOW_SHIFT": F.BRAKE_SLOW_SHIFT, "BRAKE_LEAD": F.BRAKE_LEAD,
        "BRAKE_DOWN": F.BRAKE_DOWN, "BRAKE_UP": F.BRAKE_UP, "BRAKE_STILL_MS": F.BRAKE_STILL_MS, "BRAKE_MOVING_MS": F.BRAKE_MOVING_MS,
        "HALT_MS": F.HALT_MS, "HELD_STILL_MS": F.HELD_STILL_MS, "HELD_FROM_8THS": F.HELD_FROM_8THS, "HELD_MIN_MA": F.HELD_MIN_MA, "BRAKE_ACCEL_Q16": F.BRAKE_ACCEL_Q16, "BRAKE_LAG_COUNTS": F.BRAKE_LAG_COUNTS, "BRAKE_FREE_COUNTS": F.BRAKE_FREE_COUNTS,
        "BACKOFF_COUNTS_S": F.BACKOFF_COUNTS_S, "BACKOFF_MIN_COUNTS": F.BACKOFF_MIN_COUNTS,
        "BACKOFF_MAX_MS": F.BACKOFF_MAX_MS, "SENSE_SETTLE_MS": F.SENSE_SETTLE_MS, "SENSE_CAL_MS": F.SENSE_CAL_MS,
        "SENSE_OFFSET_MAX_LSB": F.SENSE_OFFSET_MAX_LSB, "SENSE_CHECK_DUTY": F.SENSE_CHECK_DUTY,
        "SENSE_MIN_MA": F.SENSE_MIN_MA, "SENSE_LOW_MS": F.SENSE_LOW_MS, "SENSE_SAT_LSB": F.SENSE_SAT_LSB,
        "SENSE_SAT_MS": F.SENSE_SAT_MS, "SENSE_IDLE_MAX_MA": F.SENSE_IDLE_MAX_MA,
    }
    assert set(c) - {"ANKLE_RIG_CONFIG_H"} == set(python), \
        f"config.h and the twin name different constants: {sorted(set(c) ^ set(python) - {'ANKLE_RIG_CONFIG_H'})}"
    wrong = {k: (c[k], v) for k, v in python.items() if c[k] != v}
    assert not wrong, f"config.h (C, Python) values differ: {wrong}"


def test_the_current_sense_is_one_circuit_in_the_firmware_the_twin_and_the_emulator():
    """The firmware's mA per ADC count is what the plants' sense resistor and ADC reference give,
    the twin's plant has the emulator's sense circuit, and the host's default limit is under the
    compiled ceiling (WIRING.md section 8)."""
    c = c_defines(CONFIG_H)
    text = EMULATOR.read_text(encoding="utf-8")
    body = re.search(r"static const sense_par_t SENSE = \{(.*?)\};", text, re.S).group(1)
    sense = {k: c_value(v) for k, v in re.findall(r"\.(\w+)\s*=\s*([^,]+?)\s*(?:,|$)", body, re.M)}
    assert sense == {"r": plant.R_SENSE_OHM, "rc": plant.SENSE_RC_S, "vref_mv": plant.ADC_VREF_MV}
    assert c["SENSE_MA_PER_LSB"] == plant.ADC_VREF_MV / 1024 / plant.R_SENSE_OHM
    # full scale is beyond what the bridge can draw (a stall at full drive): saturation means a fault
    assert c["SENSE_SAT_LSB"] * c["SENSE_MA_PER_LSB"] > plant.VS / (plant.R_OHM + plant.R_SENSE_OHM) * 1000
    from hil.base import DEFAULT_CURRENT_LIMIT_A
    assert 0 < DEFAULT_CURRENT_LIMIT_A * 1000 <= c["CURRENT_CEILING_MA"]
    # the servo's fixed-point coefficients are the gains (hilproto.c derives them as the twin does)
    assert F.KP_Q4 / 16 == c["PID_KP"] and abs(F.KI_Q8 / 256 * 1000 - c["PID_KI"]) < 0.01 * c["PID_KI"]
    assert abs(F.KD_Q10 / 16 / 1024 - c["PID_KD"]) < 1e-3 and abs(F.VF_Q10 / 1024 - c["VEL_FILTER"]) < 1e-3


def test_the_hosts_firmware_defaults_are_config_h():
    """FirmwareInfo's defaults (what a host assumes before the handshake) are the compiled ones."""
    c = c_defines(CONFIG_H)
    info = FirmwareInfo(protocol_version=P.PROTOCOL_VERSION, firmware_version="?")
    deg = 360.0 / c["CPR_PSI"]
    assert info.counts_per_rev == (c["CPR_PSI"], c["CPR_THETA"], c["CPR_PHI"])
    assert (info.control_rate_hz, info.setpoint_rate_hz) == (c["CONTROL_RATE_HZ"], c["SETPOINT_RATE_HZ"])
    assert info.limit_deg == ((c["LIMIT_MIN_COUNTS"] * deg, c["LIMIT_MAX_COUNTS"] * deg),) * 2
    assert info.max_velocity_dps == (c["VMAX_COUNTS_S"] * deg,) * 2
    assert info.max_acceleration_dps2 == (c["AMAX_COUNTS_S2"] * deg,) * 2


def test_fault_bits_agree_in_the_firmware_faults_py_and_protocol_md():
    c = c_defines(SKETCH, "FAULT_")
    py = {k: v for k, v in vars(faults).items() if k.startswith("FAULT_") and isinstance(v, int)}
    assert c == py, f"fault bits differ: C {c}, ankle_ocp/faults.py {py}"
    assert faults.FAULT_NAMES == {v: k[len("FAULT_"):].lower() for k, v in c.items()}
    table = dict(re.findall(r"^\| (0x[0-9A-Fa-f]{4}) \| (\w+)\s*\|", PROTOCOL_MD.read_text(encoding="utf-8"), re.M))
    assert {int(k, 16): v for k, v in table.items()} == faults.FAULT_NAMES, "PROTOCOL.md's fault table differs"


def test_wire_constants_agree_with_hilproto_h():
    c = c_defines(HILPROTO_H, "HP_")
    assert c["HP_PROTOCOL_VERSION"] == P.PROTOCOL_VERSION == F.PROTOCOL_VERSION
    assert (c["HP_MAX_ENCODED"], c["HP_HDR_LEN"]) == (P.MAX_ENCODED, P.HDR_LEN)
    types = {k[3:]: v for k, v in c.items() if k[3:] in P.TYPE_NAMES.values()}
    assert types == {name: t for t, name in P.TYPE_NAMES.items()}
    lengths = {k[3:-4]: v for k, v in c.items() if k.endswith("_LEN") and k != "HP_HDR_LEN"}
    assert lengths == {P.TYPE_NAMES[t]: n for t, n in P.D2H_BODY_LEN.items() if P.TYPE_NAMES[t] + "_LEN" in
                       {k[3:] for k in c}}
    alias = {"fault": "fault_latched"}
    nack = {v: alias.get(k[len("HP_NACK_"):].lower(), k[len("HP_NACK_"):].lower())
            for k, v in c.items() if k.startswith("HP_NACK_")}
    assert nack == P.NACK_CODES
    reasons = {v: k[len("HP_R_"):].lower() for k, v in c.items() if k.startswith("HP_R_")}
    assert reasons == dict(enumerate(P.REASONS, 1))
    verdicts = {v: k[len("HP_S_"):].lower() for k, v in c.items() if k.startswith("HP_S_")}
    assert verdicts == dict(enumerate(P.SESSION_VERDICTS))


def _emulator_motor() -> dict[str, float]:
    text = EMULATOR.read_text(encoding="utf-8")
    body = re.search(r"static const motor_par_t MOTOR = \{(.*?)\};", text, re.S).group(1)
    return {k: c_value(v) for k, v in re.findall(r"\.(\w+)\s*=\s*([^,]+?)\s*(?:,|/\*|$)", body, re.M)}


def test_the_twins_plant_is_the_emulators():
    m = _emulator_motor()
    python = {"vs": plant.VS, "drop": plant.DROP, "R": plant.R_OHM, "K": plant.K_T, "J": plant.J_MOTOR,
              "b": plant.B_VISC, "tc": plant.TC_COULOMB, "N": plant.GEAR, "eta": plant.WORM_EFFICIENCY}
    assert plant.WORM_BACK == 1 / m["eta"] - 2 > 0       # self-locking: backing away still needs the motor
    assert set(m) - {"L"} == set(python), f"motor parameters: emulator {sorted(m)}, twin {sorted(python)}"
    assert {k: m[k] for k in python} == pytest.approx(python, rel=0, abs=0)
    text = EMULATOR.read_text(encoding="utf-8")
    cpr = [int(x) for x in re.findall(r"\{'[A-Z]', \d+, \d+, (\d+)\}", text)]
    assert tuple(cpr) == F.CPR, "encoder resolutions of the emulator's plant"
    axes = re.search(r"double axes\[4\] = \{([^}]*)\}", text).group(1)
    assert tuple(float(x) for x in axes.split(",")) == DEFAULT_SIM_AXES


def test_the_emulators_foot_is_the_twins():
    """The foot's passive moment beyond the ROM (``--foot-rom``): the same law and constants."""
    c = c_defines(EMULATOR, "FOOT_")
    python = {"FOOT_M0_NM": plant.FOOT_M0_NM, "FOOT_X0_DEG": plant.FOOT_X0_DEG,
              "FOOT_EXCESS_MAX_DEG": plant.FOOT_EXCESS_MAX_DEG}
    assert c == python, f"the foot's constants differ: emulator {c}, twin {python}"


def test_the_parser_reads_what_it_claims():
    """The parser itself: expressions, suffixes, comments (so a silent misread cannot pass)."""
    assert c_value("( 160)") == 160 and c_value("(-160)") == -160 and c_value("250000UL") == 250000
    assert c_value("0.15f") == 0.15 and c_value("12.0 / 628.3") == 12.0 / 628.3 and c_value("0x0200") == 0x200
    assert c_defines(CONFIG_H)["LIMIT_MIN_COUNTS"] == -160
    with pytest.raises(AssertionError):
        c_value("HP_MAX_ENCODED - 1")
