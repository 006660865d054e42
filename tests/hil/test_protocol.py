"""Wire protocol: the Python codec and the firmware's C parser against the same vectors.

hil/test_vectors.json is shared: every vector is checked here by hil/protocol.py and by
hil/firmware/ankle_rig/hilproto.c compiled natively with gcc (+ASan/UBSan) into
hil/build/test/test_parser, plus random and truncated frames through both.
"""
from __future__ import annotations

import json
import random
import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from hil import protocol as P

ROOT = Path(__file__).resolve().parents[2]
VECTORS = json.loads((ROOT / "hil" / "test_vectors.json").read_text())
HARNESS = ROOT / "hil" / "build" / "test" / "test_parser"


def _crc_bitwise(data: bytes) -> int:
    """Independent CRC-16/XMODEM (poly 0x1021, init 0), not the one under test."""
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


# ---------------------------------------------------------------- Python codec
def test_the_crc_is_right_while_other_threads_compute_theirs():
    """The reader thread decodes telemetry while the senders encode frames: a CRC object shared
    between them gave wrong checksums, and the firmware dropped those frames as bad_crc (H59)."""
    import os
    import threading

    data = [os.urandom(n) for n in range(8, 72)]
    want = [_crc_bitwise(d) for d in data]
    wrong: list[int] = []

    def work():
        for _ in range(300):
            wrong.extend(i for i, d in enumerate(data) if P.crc16(d) != want[i])

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not wrong


def test_crc_check_value():
    assert P.crc16(b"123456789") == 0x31C3
    assert _crc_bitwise(b"123456789") == 0x31C3


def test_hand_derived_heartbeat_frame():
    # protocol 2 payload: type 09, seq u32 0, tag u32 0, then crc(those 9 bytes) big-endian.
    # COBS: block "09" ended by the first zero -> 02 09; the 7 further zeros -> 01 each; the
    # final block "crc_hi crc_lo" (no zero after it) -> 03 hi lo; then the delimiter.
    crc = _crc_bitwise(b"\x09" + b"\x00" * 8)
    hi, lo = crc >> 8, crc & 0xFF
    assert hi and lo  # no zero bytes in the CRC for this payload, so the COBS form is simple
    expect = bytes([0x02, 0x09] + [0x01] * 7 + [0x03, hi, lo, 0x00])
    assert P.encode(P.HEARTBEAT, 0) == expect
    vec = next(v for v in VECTORS["messages"] if v["name"] == "HEARTBEAT seq 0 tag 0")
    assert bytes.fromhex(vec["wire"]) == expect


def test_v2_header_layout_by_hand():
    # seq and tag little-endian u32 right after the type, before the body
    w = P.encode(P.SETPOINT, 0x01020304, P.setpoint_body(1, 2, 3), 0x0A0B0C0D)
    from cobs import cobs
    raw = cobs.decode(w[:-1])
    assert raw[:9] == bytes([0x05, 4, 3, 2, 1, 0x0D, 0x0C, 0x0B, 0x0A])
    assert raw[9:-2] == struct.pack("<iiH", 1, 2, 3)
    assert P.decode_frame(w[:-1]) == P.Message(P.SETPOINT, 0x01020304, raw[9:-2], 0x0A0B0C0D)
    assert VECTORS["protocol_version"] == P.PROTOCOL_VERSION == 3


@pytest.mark.parametrize("vec", VECTORS["messages"], ids=lambda v: v["name"])
def test_python_encode_decode_vectors(vec):
    wire = bytes.fromhex(vec["wire"])
    body = bytes.fromhex(vec["body"])
    assert P.encode(vec["type"], vec["seq"], body, vec["tag"]) == wire
    assert wire[-1] == 0 and 0 not in wire[:-1]
    known = P.H2D_BODY_LEN if vec["dir"] == "h2d" else P.D2H_BODY_LEN
    msg = P.decode_frame(wire[:-1], known)
    assert msg == P.Message(vec["type"], vec["seq"], body, vec["tag"])
    f = vec["fields"]
    if vec["type"] == P.SETPOINT:
        assert struct.unpack("<iiH", body) == (f["psi_cdeg"], f["theta_cdeg"], f["duration_ms"])
    if vec["type"] == P.HELLO_REPLY:
        h = P.parse_hello_reply(body)
        assert h.counts_per_rev == (1440, 1440, 4096) and h.firmware_version == "0.8.0"
        assert h.token == f["token"] == VECTORS["token"] and h.amax_counts_s2 == (720, 720)
        assert h.current_ceiling_ma == 1500 and body[37:39] == bytes([0xDC, 0x05])     # u16 LE at 37
    if vec["type"] == P.TELEMETRY:
        t = P.parse_telemetry(body)
        assert t.counts == (40, -20, 1000) and t.duty == (100, -255) and t.fault == 4
        assert t.cmd_q16 == (40 * 65536, -20 * 65536) and t.session_rejected == 2
        assert t.current_ma == (812, 95) and body[39:43] == struct.pack("<HH", 812, 95)
        assert t.flags & P.FLAG_BACKOFF and body[34] & 0x40
    if vec["type"] == P.SET_BOUNDS:
        assert struct.unpack("<iiiiHH", body) == (f["psi_min"], f["psi_max"], f["theta_min"], f["theta_max"],
                                                  f["limit_psi_ma"], f["limit_theta_ma"])


@pytest.mark.parametrize("vec", VECTORS["invalid"], ids=lambda v: v["name"])
def test_python_rejects_invalid_vectors(vec):
    dec = P.StreamDecoder(P.H2D_BODY_LEN)
    out = dec.feed(bytes.fromhex(vec["wire"]))
    assert out == [P.Rejected(vec["reason"])]
    assert dec.counters[vec["reason"]] == 1 and dec.counters["frames_ok"] == 0


def test_python_stream_resync():
    for s in VECTORS["streams"]:
        dec = P.StreamDecoder(P.H2D_BODY_LEN)
        got = [f"F {m.type} {m.seq} {m.tag} {m.body.hex()}" if isinstance(m, P.Message) else f"R {m.reason}"
               for m in dec.feed(bytes.fromhex(s["wire"]))]
        assert got == s["events"]


@pytest.mark.parametrize("vec", VECTORS["sessions"], ids=lambda v: v["name"])
def test_python_session_checks(vec):
    from hil.gen_test_vectors import session_verdicts
    got = session_verdicts(vec["token"], vec["last_seq"], bytes.fromhex(vec["wire"]))
    assert got == (vec["verdicts"], vec["last_seq_after"])


@pytest.mark.parametrize("vec", VECTORS["current"], ids=lambda v: v["name"])
def test_python_current_sensing_matches_vectors(vec):
    """hil.twin.firmware.current_step (the twin's mirror) tick by tick against the shared vectors."""
    from hil.gen_test_vectors import current_outputs
    assert current_outputs(vec["limit_ma"], vec["ticks"]) == vec["expect"]


def test_current_vectors_say_what_their_names_claim():
    """The vectors are not only self-consistent: the figures a reader can check by hand."""
    by = {v["name"].split(":")[0]: v for v in VECTORS["current"]}
    steady = by["at rest, calibrated, then 600 mA at duty 128"]["expect"][-1].split()
    assert abs(int(steady[14]) - 600) <= 10              # the motor current, not the bridge's 301 mA
    drive = [x.split() for x in by["over the limit"]["expect"] if x.startswith("I")][40:]
    first = next(k for k, x in enumerate(drive) if int(x[13]) & 2)
    assert 39 <= first <= 44 and abs(int(drive[-1][14]) - 1000) <= 20      # 40 ms held back, then the trip
    assert not any(int(x.split()[13]) & 2 for x in by["a transient over the limit shorter than 40 ms"]["expect"]
                   if x.startswith("I"))
    # the brake: a current rising 10 mA/ms caps the drive while still under 500 mA of the 800 mA limit,
    # never over it; steady at 600 mA or rising 1 mA/ms it does not
    rise = [x.split() for x in by["the brake, rising"]["expect"] if x.startswith("I")][40 + 60:]
    braked = next(x for x in rise if int(x[7]) < 245)
    assert 400 < int(braked[14]) < 500 and not any(int(x[13]) & 1 for x in rise)
    trip = next(k for k, x in enumerate(rise) if int(x[13]) & 2)      # halted 20 ms, then held back 40 ms
    assert trip == 40 + (20 - 1) + (40 - 1)
    # 3 counts behind its command (catching up after a brake: its current is its acceleration's) it is not
    # braked; back within 2 counts, at that current, it is at once
    behind = [x.split() for x in by["the brake, behind its command"]["expect"] if x.startswith("I")][40:]
    assert all(int(x[7]) == 245 for x in behind[:100]) and int(behind[100][7]) < 245
    # held where it is (no count) while its command goes on: the foot holds it, and it is braked however far behind
    held = [x.split() for x in by["the brake, held behind its command"]["expect"] if x.startswith("I")][40:]
    assert all(int(x[7]) == 245 for x in held[:60]) and any(int(x[7]) < 245 for x in held[60:])
    for name in ("the brake, steady", "the brake, breaking free", "the brake, accelerating"):
        assert all(int(x.split()[7]) == 245 for x in by[name]["expect"] if x.startswith("I")), name
    # held by a load (safety H51): without a count, the cap above the demand (100: it holds nothing back),
    # drawing above 6/8 of the limit trips 60 + 40 ms after the last count; under 6/8, or at 750 mA moving, not
    held = [x.split() for x in by["held by a load"]["expect"] if x.startswith("I")][40 + 30:]
    assert all(int(x[7]) > 100 for x in held) and 600 < int(held[-1][14]) < 700
    assert next(k for k, x in enumerate(held) if int(x[13]) & 2) == (60 - 1) + (40 - 1)
    for name in ("a load under 6/8", "a low limit", "moving at 750 of 800 mA"):
        assert not any(int(x.split()[13]) & 2 for x in by[name]["expect"] if x.startswith("I")), name
    for name, after in (("saturated sense", 5), ("a broken wire", 200), ("a current while the motor is off", 32)):
        ev = [int(x.split()[13]) for x in by[name]["expect"] if x.startswith("I")][40:]
        assert ev.index(next(e for e in ev if e & 4)) == after - 1, name
    for name in ("calibration refused", ):
        assert all(v["expect"][-1] == "C 15" for k, v in by.items() if k.startswith(name))
    assert by["at rest, calibrated, then 600 mA at duty 128"]["expect"][40] == "C 0"


def test_python_truncations_never_decode():
    rng = random.Random(1)
    for _ in range(300):
        body = bytes(rng.randrange(256) for _ in range(10))
        wire = P.encode(P.SETPOINT, rng.randrange(2 ** 32), body, rng.randrange(2 ** 32))
        for cut in range(1, len(wire) - 1):
            r = P.decode_frame(wire[:cut], P.H2D_BODY_LEN)
            assert isinstance(r, P.Rejected), (wire.hex(), cut)


# ---------------------------------------------------------------- C parser (native gcc)
@pytest.fixture(scope="module")
def harness():
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.fail("make and a C compiler are needed to build the native parser test")
    proc = subprocess.run(["make", "-s", "-C", str(ROOT / "hil"), "test-parser"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return HARNESS


def _run(harness, lines: list[str]) -> list[str]:
    p = subprocess.run([str(harness)], input="\n".join(lines) + "\n", capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    assert "ERROR: AddressSanitizer" not in p.stderr and "runtime error" not in p.stderr, p.stderr
    return p.stdout.splitlines()


def _events(out: list[str]) -> list[list[str]]:
    """Split harness output into per-D-command event lists (each ends with a C line)."""
    groups, cur = [], []
    for ln in out:
        cur.append(ln)
        if ln.startswith("C "):
            groups.append(cur)
            cur = []
    return groups


def test_c_crc_and_encoder_match_vectors(harness):
    msgs = VECTORS["messages"]
    out = _run(harness, ["K " + b"123456789".hex()] +
               [f"E {v['type']} {v['seq']} {v['tag']} {v['body']}" for v in msgs])
    assert out[0] == "K 31c3"
    for v, ln in zip(msgs, out[1:]):
        assert ln == "W " + v["wire"], v["name"]


def test_c_parser_accepts_h2d_vectors(harness):
    msgs = [v for v in VECTORS["messages"] if v["dir"] == "h2d"]
    groups = _events(_run(harness, ["D " + v["wire"] for v in msgs]))
    assert len(groups) == len(msgs)
    for v, g in zip(msgs, groups):
        assert g[0].rstrip() == f"F {v['type']} {v['seq']} {v['tag']} {v['body']}".rstrip(), v["name"]
        assert g[1] == "C 1 0 0 0 0 0 0"


def test_c_parser_rejects_d2h_types(harness):
    msgs = [v for v in VECTORS["messages"] if v["dir"] == "d2h"]
    for v, g in zip(msgs, _events(_run(harness, ["D " + v["wire"] for v in msgs]))):
        assert g[0] == "R unknown_type", v["name"]


COUNTER_ORDER = ["frames_ok", "bad_cobs", "truncated", "bad_crc", "unknown_type", "bad_length",
                 "oversize"]


@pytest.mark.parametrize("vec", VECTORS["invalid"], ids=lambda v: v["name"])
def test_c_parser_rejects_invalid_vectors(harness, vec):
    g = _events(_run(harness, ["D " + vec["wire"]]))[0]
    assert g[0] == "R " + vec["reason"]
    counts = [0] * 7
    counts[COUNTER_ORDER.index(vec["reason"])] = 1
    assert g[1] == "C " + " ".join(map(str, counts))


def test_c_parser_stream_resync(harness):
    for s in VECTORS["streams"]:
        g = _events(_run(harness, ["D " + s["wire"]]))[0]
        assert [ln.rstrip() for ln in g[:-1]] == [e.rstrip() for e in s["events"]]


def test_c_session_checks_match_vectors(harness):
    """The firmware's hp_session_check on the shared session vectors (token, replay, wrap)."""
    vecs = VECTORS["sessions"]
    out = _run(harness, [f"S {v['token']} {v['last_seq']} {v['wire']}" for v in vecs])
    groups, cur = [], []
    for ln in out:
        if ln.startswith("L "):
            groups.append((cur, int(ln.split()[1])))
            cur = []
        else:
            cur.append(ln)
    assert len(groups) == len(vecs)
    for v, (lines, last) in zip(vecs, groups):
        assert [ln[2:] for ln in lines] == v["verdicts"], v["name"]     # "V ok", "R unknown_type ok"
        assert last == v["last_seq_after"], v["name"]


def test_c_current_sensing_matches_vectors(harness):
    """The firmware's hp_current_step (native build) on the same ticks: the same state, bit for bit."""
    vecs = VECTORS["current"]
    out = _run(harness, [f"I {v['limit_ma']} " + " ".join(v["ticks"]) for v in vecs])
    k = 0
    for v in vecs:
        got = out[k:k + len(v["expect"])]
        k += len(v["expect"])
        assert got == v["expect"], v["name"]
    assert k == len(out)


@pytest.mark.parametrize("vec", VECTORS["pid"], ids=lambda v: v["name"])
def test_python_servo_matches_vectors(vec):
    from hil.gen_test_vectors import pid_outputs
    assert pid_outputs(vec["ticks"]) == vec["expect"]


def test_servo_vectors_say_what_their_names_claim():
    by = {v["name"]: v for v in VECTORS["pid"]}
    step = [int(x.split()[1]) for x in by["a 3-count step held 200 ms"]["expect"]]
    assert step[0] == round(30 * 3 + 0.3 * 3) and step[-1] == 90 + 120   # KP 30 duty/count, KI 0.3 a tick up to 120
    cap = [x.split() for x in by["held at a cap of 60: no wind-up"]["expect"]]
    assert int(cap[149][2]) == int(cap[10][2])                    # the integral held while at the cap
    far = [int(x.split()[1]) for x in by["an error far past the clamp (500 counts), then back"]["expect"]]
    assert far[19] == 245 and far[-1] == -245


def test_c_servo_matches_vectors(harness):
    """The firmware's hp_pid_step (native build): the same demand, velocity and integral, bit for bit."""
    vecs = VECTORS["pid"]
    out = _run(harness, ["P " + " ".join(v["ticks"]) for v in vecs])
    k = 0
    for v in vecs:
        assert out[k:k + len(v["expect"])] == v["expect"], v["name"]
        k += len(v["expect"])


def test_c_and_python_current_sensing_agree_on_random_ticks(harness):
    """Random readings, duties and demands (the limiter's every branch): C and Python agree."""
    from hil.gen_test_vectors import current_outputs
    rng = random.Random(28)
    runs = []
    for _ in range(40):
        ticks = ["cal"] if rng.random() < 0.1 else []
        for _ in range(rng.randrange(50, 400)):
            if rng.random() < 0.02:
                ticks.append("cal")
                continue
            n = rng.choice([0, 3, 4, 4, 4, 5, 8])
            raw = rng.choice([0, 2, rng.randrange(1024), 1023])
            duty = rng.choice([0, rng.randrange(-245, 246)])
            ticks.append(f"{raw * n},{n},{duty},{duty + rng.randrange(-40, 41)},{rng.randrange(2)},{int(rng.random() < 0.8)}")
        runs.append((rng.choice([1, 300, 800, 1500]), ticks))
    out = _run(harness, [f"I {lim} " + " ".join(t) for lim, t in runs])
    k, events = 0, 0
    for lim, ticks in runs:
        want = current_outputs(lim, ticks)
        assert out[k:k + len(want)] == want
        k += len(want)
        events += sum(1 for w in want if w.startswith("I") and int(w.split()[13]))
    assert events > 100


def test_c_and_python_agree_on_random_and_truncated_streams(harness):
    """Random byte soup, truncated and bit-flipped frames: the C parser and the Python decoder
    give the same events and the same counters."""
    rng = random.Random(4242)
    streams = []
    for _ in range(400):
        kind = rng.randrange(3)
        if kind == 0:
            s = bytes(rng.choice([0, rng.randrange(1, 256)]) for _ in range(rng.randrange(1, 90)))
        else:
            t = rng.choice(list(P.H2D_BODY_LEN))
            w = bytearray(P.encode(t, rng.randrange(2 ** 32),
                                   bytes(rng.randrange(256) for _ in range(P.H2D_BODY_LEN[t])),
                                   rng.randrange(2 ** 32)))
            if kind == 1:
                w = w[:rng.randrange(1, len(w) - 1)] + b"\x00"
            else:
                i = rng.randrange(len(w) - 1)
                w[i] ^= 1 << rng.randrange(8)
                if w[i] == 0:
                    w[i] = 0x55
            s = bytes(w) + P.encode(P.HEARTBEAT, 1)  # a good frame after each bad one
        streams.append(s)
    groups = _events(_run(harness, ["D " + s.hex() for s in streams]))
    assert len(groups) == len(streams)
    n_rejected = 0
    for s, g in zip(streams, groups):
        dec = P.StreamDecoder(P.H2D_BODY_LEN)
        py = [f"F {m.type} {m.seq} {m.tag} {m.body.hex()}" if isinstance(m, P.Message) else f"R {m.reason}"
              for m in dec.feed(s)]
        c = [ln.rstrip() for ln in g[:-1]]
        assert c == [x.rstrip() for x in py], s.hex()
        assert g[-1] == "C " + " ".join(str(dec.counters[k]) for k in COUNTER_ORDER)
        n_rejected += sum(1 for x in py if x.startswith("R"))
    assert n_rejected > 300  # the corpus really exercised the rejection paths


def test_c_parser_fuzz_invariants(harness):
    out = _run(harness, ["Z 1 30000 120", "Z 99 30000 30"])
    for ln in out:
        assert ln.startswith("Z ok"), ln
        frames, rejects = map(int, ln.split()[2:])
        assert frames > 1000 and rejects > 10000
