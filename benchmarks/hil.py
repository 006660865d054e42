"""HIL benchmark on the emulator: firmware control-loop rate and tick time, flash and RAM use,
telemetry rate, serial bandwidth, command latency (setpoint -> telemetry echo, and request -> ACK),
emulator speed vs real time.

    .venv/bin/python benchmarks/hil.py [--seconds 4]

Numbers come from the firmware itself (loop counter and millis() in telemetry), the host's
byte counters and the emulator's own speed meter.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil import protocol as P  # noqa: E402
from hil.emulator_rig import FIRMWARE_ELF, EmulatorRig  # noqa: E402


def _cpu_s(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _avr_size() -> tuple[int, int, int]:
    """(.text, .data, .bss) bytes of the built firmware (avr-size)."""
    out = subprocess.run(["avr-size", str(FIRMWARE_ELF)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(x) for x in out.splitlines()[1].split()[:3])
    return text, data, bss


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="streaming duration")
    args = ap.parse_args(argv)

    rows = []
    with EmulatorRig() as rig:
        with rig.homing():                      # protocol 2: ZERO in the homing state,
            rig.zero()
        rig.set_bounds((-10, 10), (-10, 10))    # session bounds before ENABLE
        rig.enable()
        rig.drain_telemetry()
        rx0, tx0, cpu0, w0 = rig.bytes_rx, rig.bytes_tx, _cpu_s(rig.proc.pid), time.monotonic()
        t_sim0 = rig.truth()["t"]
        # stream a 0.5 Hz, 5 deg sine at 100 Hz; measure setpoint -> telemetry echo latency
        lat_echo = []
        dt = 0.01
        n = int(args.seconds / dt)
        sent = {}
        t0 = time.monotonic()
        for k in range(n):
            p = 5.0 * math.sin(2 * math.pi * 0.5 * k * dt)
            rig.send_setpoint(p, -p)
            sent[k] = (time.monotonic(), round(p * 100) / 100)      # what goes on the wire
            d = t0 + (k + 1) * dt - time.monotonic()
            if d > 0:
                time.sleep(d)
        wall = time.monotonic() - w0
        moving = rig.status()                   # the tick times while streaming the sine
        tms = rig.drain_telemetry()
        cpu = _cpu_s(rig.proc.pid) - cpu0
        t_sim1 = rig.truth()["t"]
        rx, tx = rig.bytes_rx - rx0, rig.bytes_tx - tx0

        loop_rate = (tms[-1].loop_count - tms[0].loop_count) / (tms[-1].t_s - tms[0].t_s)
        tele_rate = (len(tms) - 1) / (tms[-1].host_time_s - tms[0].host_time_s)
        tele_fw_rate = (len(tms) - 1) / (tms[-1].t_s - tms[0].t_s)

        # setpoint -> echo: isolated small steps from rest; latency until the first telemetry
        # frame whose commanded value has moved (transport + parse + next 10 ms telemetry slot)
        rig.send_setpoint(0.0, 0.0, duration_s=0.2, wait=True)
        for _ in range(10):
            rig.heartbeat()
            time.sleep(0.025)
        for k in range(30):
            target = 0.2 if k % 2 == 0 else 0.0
            old = rig.telemetry().psi_cmd_deg
            rig.drain_telemetry()
            t_send = rig.clock.now()                 # (telemetry is stamped on the board's clock)
            rig.send_setpoint(target, 0.0, duration_s=0.01)
            deadline = time.monotonic() + 0.2
            while time.monotonic() < deadline:
                tm = rig.next_telemetry()
                if abs(tm.psi_cmd_deg - old) > 1e-3:
                    lat_echo.append(tm.host_time_s - t_send)
                    break
            for _ in range(3):
                rig.heartbeat()
                time.sleep(0.013 + 0.003 * (k % 3))
        # request -> ACK round trip (HEARTBEAT with wait) and GET_STATUS
        rtt = []
        for _ in range(50):
            t = time.monotonic()
            rig._request(P.HEARTBEAT)
            rtt.append(time.monotonic() - t)
            time.sleep(0.005)
        st = rig.status()
        speed = rig.truth()["speed"]
        tick_moving = (moving.mean_tick_us, moving.max_tick_us)

    baud_cap = 250000 / 10.0
    size = _avr_size()
    rows += [
        ("control loop rate (firmware loop counter / millis)", f"{loop_rate:8.1f} Hz"),
        ("control tick while streaming, mean of 1024 (STATUS mean_tick_us)", f"{tick_moving[0]:8d} us"),
        ("longest control tick since reset (STATUS max_tick_us)", f"{tick_moving[1]:8d} us"),
        ("firmware flash (.text + .data, avr-size)", f"{size[0] + size[1]:8d} B of 262144"),
        ("firmware static RAM (.data + .bss)", f"{size[1] + size[2]:8d} B of 8192"),
        ("telemetry rate (host clock)", f"{tele_rate:8.1f} Hz"),
        ("telemetry rate (firmware clock)", f"{tele_fw_rate:8.1f} Hz"),
        ("serial device->host", f"{rx / wall:8.0f} B/s ({100 * rx / wall / baud_cap:4.1f} % of 250 kBd)"),
        ("serial host->device (100 Hz setpoints)", f"{tx / wall:8.0f} B/s ({100 * tx / wall / baud_cap:4.1f} % of 250 kBd)"),
        ("setpoint -> commanded in telemetry (isolated step), median", f"{1e3 * statistics.median(lat_echo):8.1f} ms"),
        ("setpoint -> commanded in telemetry (isolated step), max", f"{1e3 * max(lat_echo):8.1f} ms"),
        ("request -> ACK round trip, median", f"{1e3 * statistics.median(rtt):8.2f} ms"),
        ("request -> ACK round trip, max", f"{1e3 * max(rtt):8.2f} ms"),
        ("emulator speed (sim time / wall time, streaming)", f"{(t_sim1 - t_sim0) / wall:8.3f} x"),
        ("emulator speed (its own meter)", f"{speed:8.3f} x"),
        ("emulator CPU use", f"{100 * cpu / wall:8.1f} % of one core"),
        ("frames rejected by firmware during run", f"{st.bad_crc + st.bad_cobs + st.truncated + st.unknown_type + st.bad_length + st.oversize:8d}"),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"{'HIL benchmark (emulator)':<{w}}  value")
    print("-" * (w + 24))
    for k, v in rows:
        print(f"{k:<{w}}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
