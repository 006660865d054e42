"""Regenerate hil/test_vectors.json (``python -m hil.gen_test_vectors``).

The vectors pin the wire format: every message type -> exact bytes, and invalid frames with the
reason the receiver must give. They are checked by tests/hil/test_protocol.py against BOTH the
Python codec (hil/protocol.py) and the firmware's C parser compiled natively
(hil/firmware/test/test_parser.c + hil/firmware/ankle_rig/hilproto.c). One vector
(HEARTBEAT seq 0) is also derived by hand in the test, so the file is not only self-consistent.
Protocol 2 and 3: every frame has a u32 seq and a u32 tag (session token / session number); the
``sessions`` vectors pin the session checks (token, strictly increasing seq). Protocol 3 adds the
current limits to SET_BOUNDS and the motor currents to TELEMETRY; the ``current`` vectors pin the
1 kHz current sensing (hp_current_step: filters, calibration, limiter, back-off trip, sense faults)
tick by tick, checked against hil.twin.firmware.current_step and the C harness.
"""
from __future__ import annotations

import json
import random
import struct
from pathlib import Path

from cobs import cobs

from hil import protocol as P
from hil.twin import firmware as F

OUT = Path(__file__).resolve().parent / "test_vectors.json"


def _raw_frame(payload_wo_crc: bytes) -> bytes:
    return cobs.encode(payload_wo_crc + struct.pack(">H", P.crc16(payload_wo_crc))) + b"\x00"


def build() -> dict:
    msgs = []

    def add(name, direction, t, seq, body=b"", fields=None, tag=TOKEN):
        msgs.append({"name": name, "dir": direction, "type": t, "seq": seq, "tag": tag, "body": body.hex(),
                     "wire": P.encode(t, seq, body, tag).hex(), "fields": fields or {}})

    add("HELLO v3", "h2d", P.HELLO, 1, bytes([3]), {"version": 3}, tag=0)
    add("HELLO v2 (mismatch)", "h2d", P.HELLO, 2, bytes([2]), {"version": 2}, tag=0)
    for t in (P.ENABLE, P.DISABLE, P.ZERO, P.ESTOP, P.CLEAR_FAULT, P.HEARTBEAT, P.GET_STATUS,
              P.HOME_BEGIN, P.HOME_END):
        add(P.TYPE_NAMES[t], "h2d", t, 0x10 + t, b"")
    add("HEARTBEAT seq 0 tag 0", "h2d", P.HEARTBEAT, 0, b"", tag=0)
    add("HEARTBEAT seq 2^32-1", "h2d", P.HEARTBEAT, 0xFFFFFFFF, b"")
    add("SETPOINT +12.34/-5.00 deg 10 ms", "h2d", P.SETPOINT, 42,
        struct.pack("<iiH", 1234, -500, 10), {"psi_cdeg": 1234, "theta_cdeg": -500, "duration_ms": 10})
    add("SETPOINT zeros (COBS zero runs)", "h2d", P.SETPOINT, 0x100, struct.pack("<iiH", 0, 0, 0),
        {"psi_cdeg": 0, "theta_cdeg": 0, "duration_ms": 0})
    add("SETPOINT -40/+40 deg 2 s", "h2d", P.SETPOINT, 70000, struct.pack("<iiH", -4000, 4000, 2000),
        {"psi_cdeg": -4000, "theta_cdeg": 4000, "duration_ms": 2000})
    add("SET_TELEMETRY_RATE 50", "h2d", P.SET_TELEMETRY_RATE, 7, struct.pack("<H", 50), {"hz": 50})
    add("SET_BOUNDS psi [-20, 15], theta [-10.5, 12.25] deg, 0.8 / 1.2 A", "h2d", P.SET_BOUNDS, 8,
        P.bounds_body((-2000, 1500), (-1050, 1225), (800, 1200)),
        {"psi_min": -2000, "psi_max": 1500, "theta_min": -1050, "theta_max": 1225, "limit_psi_ma": 800,
         "limit_theta_ma": 1200})
    hr = P.HelloReply(3, "0.8.0", True, (1440, 1440, 4096), 1000, 100, ((-160, 160), (-160, 160)),
                      (180, 180), 100, TOKEN, (720, 720), 1500)
    add("HELLO_REPLY", "d2h", P.HELLO_REPLY, 1, P.build_hello_reply(hr), {"token": TOKEN}, tag=3)
    add("ACK ENABLE", "d2h", P.ACK, 0x12, bytes([P.ENABLE]), tag=3)
    add("NACK SETPOINT limit", "d2h", P.NACK, 42, bytes([P.SETPOINT, 2]), {"code": "limit"}, tag=3)
    add("NACK ZERO not_homing", "d2h", P.NACK, 43, bytes([P.ZERO, 13]), {"code": "not_homing"}, tag=3)
    add("NACK ENABLE sense", "d2h", P.NACK, 44, bytes([P.ENABLE, 15]), {"code": "sense"}, tag=3)
    add("NACK SETPOINT backoff", "d2h", P.NACK, 45, bytes([P.SETPOINT, 16]), {"code": "backoff"}, tag=3)
    tf = P.TelemetryFrame(123456, 123450, (40, -20, 1000), (40 * 65536, -20 * 65536), (100, -255),
                          0x0004, 0x03 | P.FLAG_BOUNDS_SET | P.FLAG_ZEROED | P.FLAG_BACKOFF, 7, 2, (812, 95))
    add("TELEMETRY", "d2h", P.TELEMETRY, 200000, P.build_telemetry(tf), tag=3)
    add("STATUS", "d2h", P.STATUS, 9, struct.pack("<15H", 100, 1, 2, 3, 4, 5, 6, 7, 8, 0x0001, 9, 10, 11, 412, 263),
        tag=3)

    inv = []

    def bad(name, wire: bytes, reason):
        inv.append({"name": name, "wire": wire.hex(), "reason": reason})

    good = P.encode(P.SETPOINT, 42, struct.pack("<iiH", 1234, -500, 10), TOKEN)
    for i in range(len(good) - 5, 0, -1):      # a body byte (not a COBS code byte)
        flip = bytearray(good)
        flip[i] ^= 0x10
        if 0 not in flip[:-1] and _reason(bytes(flip[:-1])) == "bad_crc":
            break
    bad("SETPOINT, one bit flipped in the body", bytes(flip), "bad_crc")
    crcbad = bytearray(good)
    crcbad[-2] ^= 0xFF
    if crcbad[-2] == 0:
        crcbad[-2] = 0x01
    bad("SETPOINT, CRC byte changed", bytes(crcbad), "bad_crc")
    bad("COBS code byte runs past the end", bytes([0x05, 0x01, 0x02, 0x00]), "bad_cobs")
    bad("SETPOINT, last 3 encoded bytes lost", good[:-4] + b"\x00",
        _reason(good[:-4]))
    bad("SETPOINT, first byte lost", good[1:], _reason(good[1:-1]))
    bad("2-byte payload (no room for CRC)", _cobs(b"\x09\x00") + b"\x00", "truncated")
    bad("single byte", bytes([0x01, 0x00]), "truncated")
    bad("protocol-1 HEARTBEAT (u8 seq, no tag)", _raw_frame(bytes([P.HEARTBEAT, 5])), "truncated")
    bad("header without the last tag byte", _raw_frame(_hdr(P.HEARTBEAT, 5)[:-1]), "truncated")
    bad("unknown type 0x55 with valid CRC", _raw_frame(_hdr(0x55, 3)), "unknown_type")
    bad("device-to-host type sent to the firmware", P.encode(P.TELEMETRY, 1, b"\x00" * 39, TOKEN),
        "unknown_type")
    bad("SETPOINT body 9 bytes", _raw_frame(_hdr(P.SETPOINT, 1) + b"\x01" * 9), "truncated")
    bad("SETPOINT body 11 bytes", _raw_frame(_hdr(P.SETPOINT, 1) + b"\x01" * 11), "bad_length")
    bad("SET_BOUNDS body 15 bytes", _raw_frame(_hdr(P.SET_BOUNDS, 1) + b"\x01" * 15), "truncated")
    bad("HEARTBEAT with a body byte", _raw_frame(_hdr(P.HEARTBEAT, 1) + b"\x07"), "bad_length")
    bad("65 non-zero bytes before the delimiter", b"\x41" * 65 + b"\x00", "oversize")

    rng = random.Random(20240601)
    for k in range(6):
        junk = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(3, 40)))
        bad(f"random bytes #{k}", junk + b"\x00", _reason(junk))

    streams = []
    hb = P.encode(P.HEARTBEAT, 5, b"", TOKEN)
    s = b"\x13\x37\xff" + b"\x00" + hb + b"\x00\x00" + good[:-4] + b"\x00" + hb
    streams.append({"name": "junk, frame, empty frames, truncated frame, frame", "wire": s.hex(),
                    "events": ["R " + _reason(b"\x13\x37\xff"), f"F 9 5 {TOKEN} ",
                               "R " + _reason(good[:-4]), f"F 9 5 {TOKEN} "]})

    # session checks: (token, last accepted seq) then a stream of frames -> one verdict per frame
    sessions = []

    def sess(name, token, last, frames, verdicts, last_after):
        sessions.append({"name": name, "token": token, "last_seq": last,
                         "wire": b"".join(frames).hex(), "verdicts": verdicts, "last_seq_after": last_after})

    T = TOKEN
    hbt = lambda seq, tag=T: P.encode(P.HEARTBEAT, seq, b"", tag)  # noqa: E731
    sp = lambda seq, tag=T: P.setpoint(seq, 3000, -3000, 10, tag)  # noqa: E731
    sess("increasing seq, right token", T, 1, [hbt(2), sp(3), hbt(10), hbt(11)], ["ok"] * 4, 11)
    sess("duplicate and replayed seq", T, 1, [sp(2), sp(2), hbt(3), sp(2), hbt(1), hbt(4)],
         ["ok", "stale_seq", "ok", "stale_seq", "stale_seq", "ok"], 4)
    sess("forged token (a second sender)", T, 5, [sp(6, T ^ 1), sp(7, 0), hbt(6)],
         ["bad_token", "bad_token", "ok"], 6)
    sess("a refused frame does not advance seq", T, 5, [sp(100, 12345), hbt(6)], ["bad_token", "ok"], 6)
    sess("no session: everything refused, HELLO passes", 0, 0, [hbt(1, 0), sp(2, 0), P.hello(3)],
         ["bad_token", "bad_token", "hello"], 0)
    sess("no wrap: after 2^32-1 nothing", T, 0xFFFFFFFE, [hbt(0xFFFFFFFF), hbt(0), hbt(0xFFFFFFFF)],
         ["ok", "stale_seq", "stale_seq"], 0xFFFFFFFF)
    sess("unknown type: checked like any frame", T, 1,
         [_raw_frame(_hdr(0x55, 2)), _raw_frame(_hdr(0x55, 2)), _raw_frame(_hdr(0x55, 3, 7))],
         ["unknown_type ok", "unknown_type stale_seq", "unknown_type bad_token"], 2)
    return {"protocol_version": P.PROTOCOL_VERSION, "crc": "CRC-16/XMODEM (check 0x31C3)",
            "max_encoded": P.MAX_ENCODED, "token": TOKEN, "messages": msgs, "invalid": inv,
            "streams": streams, "sessions": sessions, "current": current_vectors(), "pid": pid_vectors()}


def pid_outputs(ticks: list[str]) -> list[str]:
    """What hil.twin.firmware's pid_velocity / pid_step say, in the C harness's P lines."""
    vel16 = integ = 0
    out = []
    for t in ticks:
        dc, e, v, cap = (int(x) for x in t.split(","))
        vel16 = F.pid_velocity(vel16, dc)
        dm, integ = F.pid_step(vel16, integ, e, v, cap)
        out.append(f"P {dm} {vel16} {integ}")
    return out


def pid_vectors() -> list[dict]:
    """The servo from rest on scripted errors: a step (proportional, saturation and the held
    integral), a ramp with feed-forward, the current limiter's cap, an error far past the clamp."""
    cases = []

    def case(name, ticks):
        cases.append({"name": name, "ticks": ticks, "expect": pid_outputs(ticks)})

    q = 65536
    case("a 3-count step held 200 ms", [f"0,{3 * q},0,245"] * 200)
    case("a half-count error: the integral winds", [f"0,{q // 2},0,245"] * 300 + [f"0,{-q // 2},0,245"] * 300)
    ramp = []
    for k in range(400):       # the command moves at 20 counts/s, the gimbal a count behind, counting
        ramp.append(f"{1 if k % 50 == 0 else 0},{q + (k % 50) * q // 50},{20 * q // 1000},245")
    case("a ramp: feed-forward, velocity, error", ramp)
    case("held at a cap of 60: no wind-up", [f"0,{10 * q},0,60"] * 150 + [f"0,{10 * q},0,245"] * 50)
    case("an error far past the clamp (500 counts), then back", [f"0,{500 * q},0,245"] * 20 + [f"-8,{-500 * q},0,245"] * 20)
    return cases


def _tick(raw: int, duty: int, demand: int | None = None, still: int = 1, enabled: int = 1, n: int = 4) -> str:
    """One tick of the current vectors: n samples of ``raw`` each, the duty applied, the demand."""
    return f"{raw * n},{n},{duty},{duty if demand is None else demand},{still},{enabled}"


def _raw_for(motor_ma: float, duty: int, offset_lsb: int = 2) -> int:
    """The reading (LSB) of a motor current at a duty: the bridge current through 0.5 ohm, 2.56 V."""
    return offset_lsb + int(round(motor_ma * abs(duty) / 255.0 / F.SENSE_MA_PER_LSB))


def current_outputs(limit_ma: int, ticks: list[str]) -> list[str]:
    """What hil.twin.firmware's current_step says, in the C harness's I / C lines."""
    s = F.CurrentState()
    out = []
    for t in ticks:
        if t == "cal":
            out.append(f"C {F.NACK[F.current_calibrate(s)] if F.current_calibrate(s) else 0}")
            continue
        rs, n, dp, dm, still, en, *vc = (int(x) for x in t.split(","))
        ev = F.current_step(s, rs, n, dp, dm, bool(still), bool(en), limit_ma, *vc)
        out.append("I " + " ".join(str(v) for v in (s.i, s.d_rc, s.d, s.cal, s.off, s.raw, s.cap,
                                                  s.over_ms, s.low_ms, s.sat_ms, s.idle_ms, s.rest_ms, ev,
                                                  F.current_ma(s), s.es, s.still_ms, s.move_ms, s.lim, s.brk, s.vs,
                                                  s.calm_ms)))
    return out


def current_vectors() -> list[dict]:
    """Scripted ticks of one motor's current sensing (calibration, steady drive, the limiter and
    its trip, the sense faults) and the state after each, per hil.twin.firmware.current_step."""
    rest = [_tick(2, 0, still=1, enabled=0)] * 40
    cases = []

    def case(name, limit, ticks):
        cases.append({"name": name, "limit_ma": limit, "ticks": ticks, "expect": current_outputs(limit, ticks)})

    case("at rest, calibrated, then 600 mA at duty 128", 800, rest + ["cal"] + [_tick(2, 0)] * 3
         + [_tick(_raw_for(600, 128), 128, still=0)] * 60)
    case("calibration refused: not at rest for 32 ms", 800, rest[:20] + ["cal"])
    case("calibration refused: a moving gimbal resets the rest", 800, rest[:30] + [_tick(2, 0, still=0, enabled=0)]
         + rest[:20] + ["cal"])
    case("calibration refused: 60 mA at rest (offset out of range)", 800,
         [_tick(12, 0, enabled=0)] * 40 + ["cal"])
    case("over the limit: the cap falls, held back 40 ms -> trip", 500, rest + ["cal"]
         + [_tick(_raw_for(1000, 200), 200, 230, still=0)] * 50)
    case("a transient over the limit shorter than 40 ms: no trip", 500, rest + ["cal"]
         + [_tick(_raw_for(900, 200), 200, still=0)] * 12 + [_tick(_raw_for(300, 120), 120, still=0)] * 60)
    # the brake: a current rising 10 mA a ms from 300 (a gimbal driving into the foot) is capped
    # before it reaches the limit, and halted there (the foot holds it) it trips; steady at 600 mA, or rising 1 mA a
    # ms, it is not capped
    def onset(ma):             # a drive starting at duty 160: the sense through the RC filter (3/8 a ms)
        return [_tick(2 + round((_raw_for(ma, 160) - 2) * (1 - (5 / 8) ** (k + 1))), 160, still=0) for k in range(60)]

    case("the brake, rising: 10 mA/ms towards 800, the cap falls before the limit", 800, rest + ["cal"] + onset(300)
         + [_tick(_raw_for(300 + 10 * k, 160), 160, still=0) for k in range(40)]
         + [_tick(_raw_for(700, 160), 160, still=1)] * 70)
    # a gimbal 3 counts behind its command is catching up: the same rise is its acceleration's, not braked
    case("the brake, behind its command: the same rise 3 counts behind, not braked; 2 behind, braked", 800,
         rest + ["cal"] + [t + ",0,3" for t in onset(300)] + [_tick(_raw_for(300 + 10 * k, 160), 160, still=0) + ",0,3"
                                                              for k in range(40)]
         + [_tick(_raw_for(700 + 3 * k, 160), 160, still=0) + ",0,2" for k in range(20)])
    # one that stops counting while its command goes on (a foot holds it) is braked however far behind it falls
    case("the brake, held behind its command: following, then no count while 3 to 6 counts behind, braked", 800,
         rest + ["cal"] + [t + ",0,1" for t in onset(300)]
         + [_tick(_raw_for(300 + 10 * k, 160), 160, still=1) + f",0,{3 + k // 10}" for k in range(40)])
    case("the brake, steady: at 600 mA, or rising 1 mA/ms, is not braked", 800, rest + ["cal"] + onset(600)
         + [_tick(_raw_for(600 + k, 160), 160, still=0) for k in range(100)])
    case("the brake, accelerating: the same rise while the command accelerates at 180 deg/s^2, not braked", 800,
         rest + ["cal"] + [t + f",{47 * k}" for k, t in enumerate(onset(300))]
         + [_tick(_raw_for(300 + 10 * k, 160), 160, still=0) + f",{47 * (60 + k)}" for k in range(40)])
    case("the brake, breaking free: rising 10 mA/ms, the gimbal still, then moving: not braked", 800,
         rest + ["cal"] + [_tick(_raw_for(10 * k, 160), 160, still=1) for k in range(60)]
         + [_tick(_raw_for(600 - 10 * k, 160), 160, still=int(k % 4 != 0)) for k in range(40)])
    # held by a load: no count for 60 ms while drawing above 6/8 of the limit, the cap above the demand
    # (the limiter's cap back up after the onset): held back, so the trip 40 ms later; under 6/8, or moving, not
    for ma, name in ((650, "held by a load: halted at 650 of 800 mA, the cap above the demand: trip after 60 + 40 ms"),
                     (550, "a load under 6/8: halted at 550 of 800 mA: no trip")):
        case(name, 800, rest + ["cal"] + [_tick(_raw_for(ma, 100), 100, still=0)] * 30
             + [_tick(_raw_for(ma, 100), 100, still=1)] * 120)
    case("a low limit: halted at 580 of 700 mA, above 6/8 but under HELD_MIN_MA: no trip", 700, rest + ["cal"]
         + [_tick(_raw_for(580, 100), 100, still=0)] * 30 + [_tick(_raw_for(580, 100), 100, still=1)] * 120)
    case("moving at 750 of 800 mA: no trip", 800, rest + ["cal"] + [_tick(_raw_for(750, 100), 100, still=int(k % 10 != 0))
                                                                    for k in range(150)])
    case("saturated sense: fault after 5 ms", 800, rest + ["cal"] + [_tick(1023, 150, still=0)] * 8)
    case("a broken wire: driven at 150, reads nothing: fault after 200 ms", 800, rest + ["cal"]
         + [_tick(2, 150, still=0)] * 205)
    case("a current while the motor is off: fault after 32 ms", 800, rest + ["cal"] + [_tick(22, 0)] * 40)
    case("3, 5 and no samples in a tick", 800, rest + ["cal"] + [_tick(50, 150, n=3, still=0), _tick(50, 150, n=5, still=0),
                                                             _tick(50, 150, n=0, still=0)] * 4)
    return cases


TOKEN = 0x5EC2E7A1        #: the session token of the vectors


def _hdr(t: int, seq: int, tag: int = TOKEN) -> bytes:
    return struct.pack("<BII", t, seq, tag)


def session_verdicts(token: int, last_seq: int, wire: bytes) -> tuple[list[str], int]:
    """What hil.protocol.Session says about a stream (mirrors the C harness's S command)."""
    ses = P.Session(token, last_seq)
    out = []
    for r in P.StreamDecoder(P.H2D_BODY_LEN).feed(wire):
        if isinstance(r, P.Rejected):
            out.append(f"unknown_type {ses.check(r.header)}" if r.reason == "unknown_type" and r.header
                       else r.reason)
        elif r.type == P.HELLO:
            out.append("hello")
        else:
            out.append(ses.check(r))
    return out, ses.last_seq


def _cobs(b: bytes) -> bytes:
    return cobs.encode(b)


def _reason(enc: bytes) -> str:
    r = P.decode_frame(enc, P.H2D_BODY_LEN)
    assert isinstance(r, P.Rejected), enc.hex()
    return r.reason


if __name__ == "__main__":
    _vec = build()
    for _s in _vec["sessions"]:        # the Python model agrees with what the file pins
        assert session_verdicts(_s["token"], _s["last_seq"], bytes.fromhex(_s["wire"])) == \
            (_s["verdicts"], _s["last_seq_after"]), _s["name"]
    OUT.write_text(json.dumps(_vec, indent=1) + "\n")
    print(f"wrote {OUT}")
