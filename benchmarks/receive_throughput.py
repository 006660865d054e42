"""Does the firmware read the host's frames as fast as the line brings them? On the emulator (the
real firmware, motors enabled, heartbeats from a thread), bursts of N setpoints written to the
serial port in one write, at 250 kbaud back to back, and the firmware's parser counters read before
and after: frames parsed whole, and frames broken (a receive ring that overflowed drops bytes, and the
frame they belonged to fails its CRC or COBS). Then the same with the host's senders and reader
computing checksums at once (the reader decoding telemetry while setpoints and heartbeats are
encoded in two threads), which a shared CRC object broke (safety H59).

    nice -n 10 .venv/bin/python benchmarks/receive_throughput.py [--bursts 8,12,16,20,30,40,60] [--repeats 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hil import protocol as P                                     # noqa: E402
from hil.emulator_rig import EmulatorRig                           # noqa: E402
from tests.helpers import Heartbeat, arm                           # noqa: E402

BROKEN = ("bad_crc", "bad_cobs", "truncated", "unknown_type", "bad_length", "oversize")


def burst(rig: EmulatorRig, n: int) -> tuple[int, int, int]:
    """Write n setpoints (to where the command is: no motion) in one write; (bytes, whole, broken)."""
    rig.clock.board_sleep(0.3)
    before = rig.status()
    with rig._wlock:
        data = b""
        for _ in range(n):
            rig._seq += 1
            data += P.setpoint(rig._seq, 0, 0, 10, rig.token)
        rig._ser.write(data)
    rig.clock.board_sleep(0.3)
    after = rig.status()
    d = {k: getattr(after, k) - getattr(before, k) for k in dataclasses.asdict(after)}
    return len(data), d["frames_ok"], sum(d[k] for k in BROKEN)


def two_senders(rig: EmulatorRig, seconds: float) -> tuple[int, int]:
    """One thread streams setpoints at 100 Hz, another heartbeats at 100 Hz, while the reader
    decodes telemetry: (frames sent, broken)."""
    before = rig.status()
    stop, sent = threading.Event(), [0, 0]

    def send(i: int) -> None:
        while not stop.is_set():
            if i == 0:
                rig.send_setpoint(0.0, 0.0, 0.01)
            else:
                rig.heartbeat()
            sent[i] += 1
            rig.clock.sleep(0.01)

    threads = [threading.Thread(target=send, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    rig.clock.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    rig.clock.board_sleep(0.3)
    after = rig.status()
    return sum(sent), sum(getattr(after, k) - getattr(before, k) for k in BROKEN)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bursts", default="8,12,16,20,30,40,60")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--senders-s", type=float, default=10.0)
    a = ap.parse_args()
    sizes = [int(x) for x in a.bursts.split(",")]
    rig = EmulatorRig()
    rig.connect()
    try:
        arm(rig)
        fw = rig.info.firmware_version
        print(f"firmware {fw} on the emulator; bursts of setpoints in one write, {a.repeats} repeats each")
        print(f"{'setpoints':>9} {'bytes':>6} {'frames whole (all repeats)':>28} {'broken':>7}")
        with Heartbeat(rig, 0.03):
            for n in sizes:
                whole = broken = 0
                for _ in range(a.repeats):
                    nbytes, ok, bad = burst(rig, n)
                    whole, broken = whole + ok, broken + bad
                # frames_ok counts the heartbeats of the thread too: the setpoints are whole when none broke
                print(f"{n:>9} {nbytes:>6} {whole:>28} {broken:>7}")
            sent, bad = two_senders(rig, a.senders_s)
        print(f"two senders + the reader, {a.senders_s:g} s: {sent} setpoints sent, {bad} broken")
    finally:
        rig.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
