"""Regenerate hil/test_vectors.json (``python -m hil.gen_test_vectors``).

The vectors pin the wire format: every message type -> exact bytes, and invalid frames with the
reason the receiver must give. They are checked by tests/hil/test_protocol.py against BOTH the
Python codec (hil/protocol.py) and the firmware's C parser compiled natively
(hil/firmware/test/test_parser.c + hil/firmware/ankle_rig/hilproto.c). One vector
(HEARTBEAT seq 0) is also derived by hand in the test, so the file is not only self-consistent.
Protocol 2: every frame has a u32 seq and a u32 tag (session token / session number); the
``sessions`` vectors pin the session checks (token, strictly increasing seq).
"""
from __future__ import annotations

import json
import random
import struct
from pathlib import Path

from cobs import cobs

from hil import protocol as P

OUT = Path(__file__).resolve().parent / "test_vectors.json"


def _raw_frame(payload_wo_crc: bytes) -> bytes:
    return cobs.encode(payload_wo_crc + struct.pack(">H", P.crc16(payload_wo_crc))) + b"\x00"


def build() -> dict:
    msgs = []

    def add(name, direction, t, seq, body=b"", fields=None, tag=TOKEN):
        msgs.append({"name": name, "dir": direction, "type": t, "seq": seq, "tag": tag, "body": body.hex(),
                     "wire": P.encode(t, seq, body, tag).hex(), "fields": fields or {}})

    add("HELLO v2", "h2d", P.HELLO, 1, bytes([2]), {"version": 2}, tag=0)
    add("HELLO v3 (mismatch)", "h2d", P.HELLO, 2, bytes([3]), {"version": 3}, tag=0)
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
    add("SET_BOUNDS psi [-20, 15], theta [-10.5, 12.25] deg", "h2d", P.SET_BOUNDS, 8,
        P.bounds_body((-2000, 1500), (-1050, 1225)),
        {"psi_min": -2000, "psi_max": 1500, "theta_min": -1050, "theta_max": 1225})
    hr = P.HelloReply(2, "0.2.0", True, (1440, 1440, 4096), 1000, 100, ((-160, 160), (-160, 160)),
                      (180, 180), 100, TOKEN, (720, 720))
    add("HELLO_REPLY", "d2h", P.HELLO_REPLY, 1, P.build_hello_reply(hr), {"token": TOKEN}, tag=3)
    add("ACK ENABLE", "d2h", P.ACK, 0x12, bytes([P.ENABLE]), tag=3)
    add("NACK SETPOINT limit", "d2h", P.NACK, 42, bytes([P.SETPOINT, 2]), {"code": "limit"}, tag=3)
    add("NACK ZERO not_homing", "d2h", P.NACK, 43, bytes([P.ZERO, 13]), {"code": "not_homing"}, tag=3)
    tf = P.TelemetryFrame(123456, 123450, (40, -20, 1000), (40 * 65536, -20 * 65536), (100, -255),
                          0x0004, 0x03 | P.FLAG_BOUNDS_SET | P.FLAG_ZEROED, 7, 2)
    add("TELEMETRY", "d2h", P.TELEMETRY, 200000, P.build_telemetry(tf), tag=3)
    add("STATUS", "d2h", P.STATUS, 9, struct.pack("<14H", 100, 1, 2, 3, 4, 5, 6, 7, 8, 0x0001, 9, 10, 11, 412),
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
            "streams": streams, "sessions": sessions}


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
