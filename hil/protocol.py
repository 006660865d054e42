"""Host side of the rig's wire protocol (hil/PROTOCOL.md), mirroring the firmware's C parser
(hil/firmware/ankle_rig/hilproto.c) check for check, so the shared test vectors
(hil/test_vectors.json) hold for both.

Frame (protocol 2 and 3): ``COBS(type, seq:u32, tag:u32, body..., crc_hi, crc_lo) 0x00``; CRC-16/XMODEM
over type+seq+tag+body. ``tag`` is the session token (host → device, 0 in HELLO) or the session
number (device → host). :class:`Session` mirrors the firmware's session checks (hp_session_check).
"""
from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

from cobs import cobs

PROTOCOL_VERSION = 3
MAX_ENCODED = 64          # longest encoded frame (without delimiter) a receiver accepts
MAX_PAYLOAD = MAX_ENCODED - 1
HDR_LEN = 9               # type u8, seq u32, tag u32
MIN_PAYLOAD = HDR_LEN + 2
SEQ_MAX = 0xFFFFFFFF      # seq is never wrapped: a session ends (new HELLO) before

# host -> device
HELLO = 0x01
ENABLE = 0x02
DISABLE = 0x03
ZERO = 0x04
SETPOINT = 0x05
ESTOP = 0x06
CLEAR_FAULT = 0x07
SET_TELEMETRY_RATE = 0x08
HEARTBEAT = 0x09
GET_STATUS = 0x0A
SET_BOUNDS = 0x0B
HOME_BEGIN = 0x0C
HOME_END = 0x0D
# device -> host
HELLO_REPLY = 0x81
ACK = 0x82
NACK = 0x83
TELEMETRY = 0x84
STATUS = 0x85

TYPE_NAMES = {
    HELLO: "HELLO", ENABLE: "ENABLE", DISABLE: "DISABLE", ZERO: "ZERO", SETPOINT: "SETPOINT",
    ESTOP: "ESTOP", CLEAR_FAULT: "CLEAR_FAULT", SET_TELEMETRY_RATE: "SET_TELEMETRY_RATE",
    HEARTBEAT: "HEARTBEAT", GET_STATUS: "GET_STATUS", SET_BOUNDS: "SET_BOUNDS",
    HOME_BEGIN: "HOME_BEGIN", HOME_END: "HOME_END", HELLO_REPLY: "HELLO_REPLY", ACK: "ACK",
    NACK: "NACK", TELEMETRY: "TELEMETRY", STATUS: "STATUS",
}

#: body length of each host->device type (what the firmware accepts)
H2D_BODY_LEN = {HELLO: 1, ENABLE: 0, DISABLE: 0, ZERO: 0, SETPOINT: 10, ESTOP: 0, CLEAR_FAULT: 0,
                SET_TELEMETRY_RATE: 2, HEARTBEAT: 0, GET_STATUS: 0, SET_BOUNDS: 20, HOME_BEGIN: 0,
                HOME_END: 0}
#: body length of each device->host type (what the host accepts)
D2H_BODY_LEN = {HELLO_REPLY: 39, ACK: 1, NACK: 2, TELEMETRY: 43, STATUS: 30}

NACK_CODES = {
    1: "bad_length", 2: "limit", 3: "velocity", 4: "fault_latched", 5: "not_enabled",
    6: "button_open", 7: "bad_value", 8: "busy", 9: "no_hello", 10: "unknown_type",
    11: "no_bounds", 12: "bounds_set", 13: "not_homing", 14: "homing", 15: "sense", 16: "backoff",
}
NACK_TEXT = {
    "limit": "outside the firmware's position limits or this session's bounds",
    "velocity": "setpoint step faster than the firmware's velocity limit",
    "fault_latched": "a fault is latched (clear it first)",
    "not_enabled": "motors are not enabled",
    "button_open": "the patient stop button is open (pressed)",
    "bad_value": "argument out of range",
    "busy": "not allowed while the motors are enabled",
    "no_hello": "no successful HELLO handshake yet",
    "unknown_type": "message type unknown to the firmware",
    "no_bounds": "no SET_BOUNDS in this session yet (the firmware enables only inside session bounds)",
    "bounds_set": "the session bounds are already set (once per session; no ZERO after them)",
    "not_homing": "only in the homing state (HOME_BEGIN ... HOME_END, motors disabled)",
    "homing": "not while in the homing state (HOME_END first)",
    "sense": "a motor-current sense reads out of its range at rest (motors off, gimbals still for 32 ms): "
             "a broken or shorted sense wire, or a gimbal still moving",
    "backoff": "the firmware is backing a gimbal off after an overload (the current limit held)",
}

#: session checks of a decoded host frame, in this order (firmware hp_session_check)
SESSION_VERDICTS = ("ok", "bad_token", "stale_seq")

#: rejection reasons, same order of checks as the C parser
REASONS = ("bad_cobs", "truncated", "bad_crc", "unknown_type", "bad_length", "oversize")

def crc16(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0), the firmware's hp_crc16. Stateless, so the reader thread
    and the senders can run it at once (a shared calculator object is not: H59)."""
    return binascii.crc_hqx(bytes(data), 0)


@dataclass(frozen=True)
class Message:
    type: int
    seq: int
    body: bytes = b""
    tag: int = 0          #: session token (host → device) or session number (device → host)

    @property
    def name(self) -> str:
        return TYPE_NAMES.get(self.type, f"0x{self.type:02X}")


@dataclass(frozen=True)
class Rejected:
    reason: str     # one of REASONS
    #: for ``unknown_type`` (valid CRC): the header, so the session checks can still apply
    header: "Message | None" = field(default=None, compare=False)


class Session:
    """The firmware's session checks (hp_session_check): a frame must carry the session token
    and a seq strictly greater than the last accepted one. No wrap: after seq 2**32-1 nothing is
    accepted until a new HELLO starts a new session."""

    def __init__(self, token: int = 0, last_seq: int = 0):
        self.token, self.last_seq = token, last_seq

    def start(self, token: int, hello_seq: int) -> None:
        self.token, self.last_seq = token, hello_seq

    def end(self) -> None:
        self.token, self.last_seq = 0, 0

    def check(self, msg: "Message") -> str:
        """'ok' (and msg.seq becomes the last accepted), 'bad_token' or 'stale_seq'."""
        if self.token == 0 or msg.tag != self.token:
            return "bad_token"
        if msg.seq <= self.last_seq:
            return "stale_seq"
        self.last_seq = msg.seq
        return "ok"


def encode(type_: int, seq: int, body: bytes = b"", tag: int = 0) -> bytes:
    """Wire bytes of one message (COBS frame including the trailing 0x00). ``tag`` = the session
    token for host frames (0 in HELLO), the session number for device frames."""
    if not (0 <= seq <= SEQ_MAX and 0 <= tag <= 0xFFFFFFFF):
        raise ValueError(f"seq {seq} / tag {tag} outside 0..2**32-1")
    raw = struct.pack("<BII", type_ & 0xFF, seq, tag) + bytes(body)
    if len(raw) + 2 > MAX_PAYLOAD:
        raise ValueError(f"payload too long ({len(raw) + 2} > {MAX_PAYLOAD} bytes)")
    raw += struct.pack(">H", crc16(raw))
    return cobs.encode(raw) + b"\x00"


def decode_frame(enc: bytes, known: dict[int, int] = H2D_BODY_LEN) -> Message | Rejected:
    """Decode one encoded frame (without its delimiter). ``known`` maps type → body length of
    the receiving side (H2D_BODY_LEN for the firmware's view, D2H_BODY_LEN for the host's)."""
    if len(enc) > MAX_ENCODED:
        return Rejected("oversize")
    try:
        dec = cobs.decode(bytes(enc))
    except cobs.DecodeError:
        return Rejected("bad_cobs")
    if len(dec) < MIN_PAYLOAD:
        return Rejected("truncated")
    if struct.unpack(">H", dec[-2:])[0] != crc16(dec[:-2]):
        return Rejected("bad_crc")
    t, s, tag = struct.unpack("<BII", dec[:HDR_LEN])
    body = dec[HDR_LEN:-2]
    want = known.get(t)
    if want is None:
        return Rejected("unknown_type", Message(t, s, b"", tag))
    if len(body) < want:
        return Rejected("truncated")
    if len(body) > want:
        return Rejected("bad_length")
    return Message(t, s, bytes(body), tag)


class StreamDecoder:
    """Byte-stream splitter + decoder with the same counters as the firmware's parser."""

    def __init__(self, known: dict[int, int] = D2H_BODY_LEN):
        self.known = known
        self.buf = bytearray()
        self.overflow = False
        self.counters = {"frames_ok": 0, **{r: 0 for r in REASONS}}

    def feed(self, data: bytes) -> list[Message | Rejected]:
        out: list[Message | Rejected] = []
        for b in data:
            if b != 0:
                if len(self.buf) < MAX_ENCODED:
                    self.buf.append(b)
                else:
                    self.overflow = True
                continue
            if self.overflow:
                self.overflow = False
                self.buf.clear()
                res: Message | Rejected = Rejected("oversize")
            elif not self.buf:
                continue
            else:
                res = decode_frame(bytes(self.buf), self.known)
                self.buf.clear()
            if isinstance(res, Message):
                self.counters["frames_ok"] += 1
            else:
                self.counters[res.reason] += 1
            out.append(res)
        return out


# ---- message bodies ----------------------------------------------------------------------
def hello(seq: int, version: int = PROTOCOL_VERSION) -> bytes:
    """HELLO carries no token (tag 0): it starts a session (refused while the motors are on)."""
    return encode(HELLO, seq, bytes([version & 0xFF]), 0)


def setpoint_body(psi_cdeg: int, theta_cdeg: int, duration_ms: int) -> bytes:
    return struct.pack("<iiH", int(psi_cdeg), int(theta_cdeg), int(duration_ms))


def setpoint(seq: int, psi_cdeg: int, theta_cdeg: int, duration_ms: int, token: int = 0) -> bytes:
    return encode(SETPOINT, seq, setpoint_body(psi_cdeg, theta_cdeg, duration_ms), token)


def bounds_body(psi_cdeg: tuple[int, int], theta_cdeg: tuple[int, int], current_limit_ma: tuple[int, int]) -> bytes:
    """SET_BOUNDS body: i32 psi_min, psi_max, theta_min, theta_max (centi-degrees), u16 current
    limit of the psi and the theta motor (mA)."""
    return struct.pack("<iiiiHH", int(psi_cdeg[0]), int(psi_cdeg[1]), int(theta_cdeg[0]),
                       int(theta_cdeg[1]), int(current_limit_ma[0]), int(current_limit_ma[1]))


def set_bounds(seq: int, psi_cdeg: tuple[int, int], theta_cdeg: tuple[int, int],
               current_limit_ma: tuple[int, int], token: int = 0) -> bytes:
    return encode(SET_BOUNDS, seq, bounds_body(psi_cdeg, theta_cdeg, current_limit_ma), token)


def set_telemetry_rate(seq: int, hz: int, token: int = 0) -> bytes:
    return encode(SET_TELEMETRY_RATE, seq, struct.pack("<H", int(hz)), token)


def simple(type_: int, seq: int, token: int = 0) -> bytes:
    return encode(type_, seq, b"", token)


def cdeg_to_q8(cdeg: int, cpr: int) -> int:
    """The firmware's conversion (cdegToQ8): centi-degrees -> counts x 256, rounded half away
    from zero."""
    num = int(cdeg) * int(cpr) * 256
    return (num + 18000) // 36000 if num >= 0 else -((-num + 18000) // 36000)


@dataclass(frozen=True)
class HelloReply:
    protocol_version: int
    firmware_version: str
    version_ok: bool
    counts_per_rev: tuple[int, int, int]
    control_rate_hz: int
    setpoint_rate_hz: int
    limits_counts: tuple[tuple[int, int], tuple[int, int]]
    vmax_counts_s: tuple[int, int]
    telemetry_rate_hz: int
    token: int = 0                          #: session token (0 if version_ok is false)
    amax_counts_s2: tuple[int, int] = (0, 0)
    current_ceiling_ma: int = 0             #: the highest current limit SET_BOUNDS accepts


_HELLO_FMT = "<BBBBBHHHHHhhhhHHHIHHH"
_TELEM_FMT = "<IIiiiiihhHBHHHH"
_STATUS_FMT = "<15H"
assert struct.calcsize(_HELLO_FMT) == D2H_BODY_LEN[HELLO_REPLY]
assert struct.calcsize(_TELEM_FMT) == D2H_BODY_LEN[TELEMETRY]
assert struct.calcsize(_STATUS_FMT) == D2H_BODY_LEN[STATUS]


def parse_hello_reply(body: bytes) -> HelloReply:
    v = struct.unpack(_HELLO_FMT, body)
    return HelloReply(protocol_version=v[0], firmware_version=f"{v[1]}.{v[2]}.{v[3]}",
                      version_ok=bool(v[4]), counts_per_rev=(v[5], v[6], v[7]),
                      control_rate_hz=v[8], setpoint_rate_hz=v[9],
                      limits_counts=((v[10], v[11]), (v[12], v[13])),
                      vmax_counts_s=(v[14], v[15]), telemetry_rate_hz=v[16], token=v[17],
                      amax_counts_s2=(v[18], v[19]), current_ceiling_ma=v[20])


def build_hello_reply(r: HelloReply) -> bytes:
    maj, mi, pa = (int(x) for x in r.firmware_version.split("."))
    return struct.pack(_HELLO_FMT, r.protocol_version, maj, mi, pa, int(r.version_ok),
                       *r.counts_per_rev, r.control_rate_hz, r.setpoint_rate_hz,
                       r.limits_counts[0][0], r.limits_counts[0][1], r.limits_counts[1][0],
                       r.limits_counts[1][1], *r.vmax_counts_s, r.telemetry_rate_hz, r.token,
                       *r.amax_counts_s2, r.current_ceiling_ma)


FLAG_ENABLED = 0x01
FLAG_BUTTON_OPEN = 0x02
FLAG_HELLO_OK = 0x04
FLAG_BOUNDS_SET = 0x08
FLAG_HOMING = 0x10
FLAG_ZEROED = 0x20        #: a ZERO was accepted since the last reset (cleared only by a reset)
FLAG_BACKOFF = 0x40       #: the firmware is backing a gimbal off after an overload (then latches it)


@dataclass(frozen=True)
class TelemetryFrame:
    millis: int
    loop_count: int
    counts: tuple[int, int, int]
    cmd_q16: tuple[int, int]      # commanded position, counts × 65536
    duty: tuple[int, int]         # -255..255
    fault: int
    flags: int
    rejected_total: int
    session_rejected: int = 0     # frames refused by the session checks (token, seq, HELLO busy)
    current_ma: tuple[int, int] = (0, 0)   # each motor's current (the firmware's estimate), mA


def parse_telemetry(body: bytes) -> TelemetryFrame:
    v = struct.unpack(_TELEM_FMT, body)
    return TelemetryFrame(millis=v[0], loop_count=v[1], counts=(v[2], v[3], v[4]),
                          cmd_q16=(v[5], v[6]), duty=(v[7], v[8]), fault=v[9], flags=v[10],
                          rejected_total=v[11], session_rejected=v[12], current_ma=(v[13], v[14]))


def build_telemetry(t: TelemetryFrame) -> bytes:
    return struct.pack(_TELEM_FMT, t.millis, t.loop_count, *t.counts, *t.cmd_q16, *t.duty,
                       t.fault, t.flags, t.rejected_total, t.session_rejected, *t.current_ma)


STATUS_FIELDS = ("frames_ok", "bad_cobs", "truncated", "bad_crc", "unknown_type", "bad_length",
                 "oversize", "nacks", "setpoints_refused", "fault", "bad_token", "stale_seq",
                 "hello_busy", "max_tick_us", "mean_tick_us")


def parse_status(body: bytes) -> dict[str, int]:
    return dict(zip(STATUS_FIELDS, struct.unpack(_STATUS_FMT, body)))


def parse_nack(body: bytes) -> tuple[int, str]:
    """(acked_type, code name)."""
    return body[0], NACK_CODES.get(body[1], f"code{body[1]}")
