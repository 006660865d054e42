"""Regenerate hil/test_vectors.json (``python -m hil.gen_test_vectors``).

The vectors pin the wire format: every message type -> exact bytes, and invalid frames with the
reason the receiver must give. They are checked by tests/test_hil_protocol.py against BOTH the
Python codec (hil/protocol.py) and the firmware's C parser compiled natively
(hil/firmware/test/test_parser.c + hil/firmware/ankle_rig/hilproto.c). One vector
(HEARTBEAT seq 0) is also derived by hand in the test, so the file is not only self-consistent.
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

    def add(name, direction, t, seq, body=b"", fields=None):
        msgs.append({"name": name, "dir": direction, "type": t, "seq": seq, "body": body.hex(),
                     "wire": P.encode(t, seq, body).hex(), "fields": fields or {}})

    add("HELLO v1", "h2d", P.HELLO, 1, bytes([1]), {"version": 1})
    add("HELLO v2 (mismatch)", "h2d", P.HELLO, 2, bytes([2]), {"version": 2})
    for t in (P.ENABLE, P.DISABLE, P.ZERO, P.ESTOP, P.CLEAR_FAULT, P.HEARTBEAT, P.GET_STATUS):
        add(P.TYPE_NAMES[t], "h2d", t, 0x10 + t, b"")
    add("HEARTBEAT seq 0", "h2d", P.HEARTBEAT, 0, b"")
    add("SETPOINT +12.34/-5.00 deg 10 ms", "h2d", P.SETPOINT, 42,
        struct.pack("<iiH", 1234, -500, 10), {"psi_cdeg": 1234, "theta_cdeg": -500, "duration_ms": 10})
    add("SETPOINT zeros (COBS zero runs)", "h2d", P.SETPOINT, 0, struct.pack("<iiH", 0, 0, 0),
        {"psi_cdeg": 0, "theta_cdeg": 0, "duration_ms": 0})
    add("SETPOINT -40/+40 deg 2 s", "h2d", P.SETPOINT, 255, struct.pack("<iiH", -4000, 4000, 2000),
        {"psi_cdeg": -4000, "theta_cdeg": 4000, "duration_ms": 2000})
    add("SET_TELEMETRY_RATE 50", "h2d", P.SET_TELEMETRY_RATE, 7, struct.pack("<H", 50), {"hz": 50})
    hr = P.HelloReply(1, "0.1.0", True, (1440, 1440, 4096), 1000, 100, ((-160, 160), (-160, 160)),
                      (180, 180), 100)
    add("HELLO_REPLY", "d2h", P.HELLO_REPLY, 1, P.build_hello_reply(hr))
    add("ACK ENABLE", "d2h", P.ACK, 0x12, bytes([P.ENABLE]))
    add("NACK SETPOINT limit", "d2h", P.NACK, 42, bytes([P.SETPOINT, 2]), {"code": "limit"})
    tf = P.TelemetryFrame(123456, 123450, (40, -20, 1000), (40 * 256, -20 * 256), (100, -255),
                          0x0004, 0x03, 7)
    add("TELEMETRY", "d2h", P.TELEMETRY, 200, P.build_telemetry(tf))
    add("STATUS", "d2h", P.STATUS, 9, struct.pack("<10H", 100, 1, 2, 3, 4, 5, 6, 7, 8, 0x0001))

    inv = []

    def bad(name, wire: bytes, reason):
        inv.append({"name": name, "wire": wire.hex(), "reason": reason})

    good = P.encode(P.SETPOINT, 42, struct.pack("<iiH", 1234, -500, 10))
    flip = bytearray(good)
    flip[3] ^= 0x10
    assert 0 not in flip[:-1]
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
    bad("unknown type 0x55 with valid CRC", _raw_frame(b"\x55\x03"), "unknown_type")
    bad("device-to-host type sent to the firmware", P.encode(P.TELEMETRY, 1, b"\x00" * 37),
        "unknown_type")
    bad("SETPOINT body 9 bytes", _raw_frame(bytes([P.SETPOINT, 1]) + b"\x01" * 9), "truncated")
    bad("SETPOINT body 11 bytes", _raw_frame(bytes([P.SETPOINT, 1]) + b"\x01" * 11), "bad_length")
    bad("HEARTBEAT with a body byte", _raw_frame(bytes([P.HEARTBEAT, 1, 7])), "bad_length")
    bad("65 non-zero bytes before the delimiter", b"\x41" * 65 + b"\x00", "oversize")

    rng = random.Random(20240601)
    for k in range(6):
        junk = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(3, 40)))
        bad(f"random bytes #{k}", junk + b"\x00", _reason(junk))

    streams = []
    hb = P.encode(P.HEARTBEAT, 5)
    s = b"\x13\x37\xff" + b"\x00" + hb + b"\x00\x00" + good[:-4] + b"\x00" + hb
    streams.append({"name": "junk, frame, empty frames, truncated frame, frame", "wire": s.hex(),
                    "events": ["R " + _reason(b"\x13\x37\xff"), "F 9 5 ",
                               "R " + _reason(good[:-4]), "F 9 5 "]})
    return {"protocol_version": P.PROTOCOL_VERSION, "crc": "CRC-16/XMODEM (check 0x31C3)",
            "max_encoded": P.MAX_ENCODED, "messages": msgs, "invalid": inv, "streams": streams}


def _cobs(b: bytes) -> bytes:
    return cobs.encode(b)


def _reason(enc: bytes) -> str:
    r = P.decode_frame(enc, P.H2D_BODY_LEN)
    assert isinstance(r, P.Rejected), enc.hex()
    return r.reason


if __name__ == "__main__":
    OUT.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {OUT}")
