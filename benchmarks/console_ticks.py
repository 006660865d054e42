"""Does a browser slow the control loop? The same plan run through the console (``ankle-ocp serve``
in a subprocess) on the twin and on the emulator, with 0 and 3 live viewers connected (WebSocket
clients reading every message), and the tick timing read from the run log: the interval between
plan ticks (mean, sd, 99th percentile, max). Each repeat runs every viewer count once, in turns, so
that the machine's drift falls on all of them; the table gives each run, then per rig and viewer
count the median over the repeats and its change against 0 viewers, beside the spread of the 0-viewer
runs among themselves (what the machine's noise alone moves).

    nice -n 10 .venv/bin/python benchmarks/console_ticks.py [--rigs sim,emulator] [--viewers 0,3] [--repeats 5]
"""
from __future__ import annotations

import argparse
import asyncio
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ankle_ocp.formats.runlog import read_run_log                             # noqa: E402
from tests.app.console.conftest import prepare_visit, start_server            # noqa: E402

PROTOCOL = {"rest_s": 1.0, "rom_deg": {"df": 20, "pf": 40, "inv": 30, "ev": 15},
            "exercise": [{"kind": "dfpf", "df_deg": 12, "pf_deg": 20, "reps": 3, "max_speed_dps": 20},
                         {"kind": "inev", "inv_deg": 12, "ev_deg": 8, "reps": 3, "max_speed_dps": 15}]}
PID = "P0001"


async def one_run(url: str, n_viewers: int) -> tuple[str, list[int]]:
    host = url.split("//")[1].rstrip("/")
    async with httpx.AsyncClient(base_url=url) as http:
        html = (await http.get(f"/patients/{PID}/visits/1")).text
        csrf = re.search(r'name="csrf" content="([^"]+)"', html).group(1)
        tab = re.search(r'name="tab" content="([^"]+)"', html).group(1)
        plan_id = re.search(r'"plan_id": "([^"]+)"', html).group(1)
        hdr = {"Cookie": "; ".join(f"{k}={v}" for k, v in http.cookies.items()), "Origin": url.rstrip("/")}
        post = lambda p, b: http.post(p, json={"tab": tab, **b}, headers={"X-CSRF-Token": csrf, "Origin": hdr["Origin"]})  # noqa: E731
        received = [0] * n_viewers

        async def viewer(i):
            async with websockets.connect(f"ws://{host}/ws?tab={tab}", additional_headers=hdr) as ws:
                async for _ in ws:
                    received[i] += 1

        async def heartbeat():
            async with websockets.connect(f"ws://{host}/ws?role=heartbeat&tab={tab}", additional_headers=hdr) as ws:
                while True:
                    await ws.send("hb")
                    await asyncio.sleep(0.1)

        tasks = [asyncio.create_task(viewer(i)) for i in range(n_viewers)]
        assert (await post("/api/lease", {})).status_code == 200
        tasks.append(asyncio.create_task(heartbeat()))
        await asyncio.sleep(0.3)
        r = await post("/api/run", {"pid": PID, "visit": 1, "plan_id": plan_id})
        assert r.status_code == 200, r.text
        while True:
            await asyncio.sleep(0.1)
            m = (await http.get("/api/state")).json()["motion"]
            if m["prompt"]:
                await post("/api/answer", {"yes": True})
            if not m["active"]:
                break
        for t in tasks:
            t.cancel()
        assert m["state"] == "done", m
        if n_viewers:
            assert min(received) > 10, received
        return m["result"]["log"], received


def timing(log: Path) -> dict:
    lg = read_run_log(log)
    t = np.asarray(lg["t_s"], float)[np.asarray(lg["phase"]) == "plan"]
    d = np.diff(t) * 1000
    return {"n": len(d), "mean": d.mean(), "sd": d.std(), "p99": np.percentile(d, 99), "max": d.max()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", default="sim,emulator")
    ap.add_argument("--viewers", default="0,3")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    counts = [int(x) for x in a.viewers.split(",")]
    rows = []
    t0 = time.monotonic()
    for rig in a.rigs.split(","):
        for rep in range(a.repeats):
            for nv in counts:
                tmp = Path(tempfile.mkdtemp(prefix="console-ticks-"))
                db, folder = prepare_visit(tmp, PROTOCOL, PID)
                server = start_server(tmp, rig=rig, db=db)
                try:
                    name, received = asyncio.run(one_run(server.url, nv))
                finally:
                    server.stop()
                rows.append((rig, nv, rep, timing(folder / name), sum(received)))
    print(f"{'rig':<9} {'viewers':>7} {'rep':>3} {'ticks':>6} {'mean ms':>8} {'sd ms':>6} {'p99 ms':>7} {'max ms':>7} "
          f"{'messages':>8}")
    for rig, nv, rep, s, msgs in rows:
        print(f"{rig:<9} {nv:>7} {rep:>3} {s['n']:>6} {s['mean']:>8.3f} {s['sd']:>6.3f} {s['p99']:>7.2f} {s['max']:>7.2f} "
              f"{msgs:>8}")
    print(f"\nmedian over {a.repeats} repeats; change against 0 viewers; the 0-viewer runs' own spread (max/min - 1)")
    print(f"{'rig':<9} {'viewers':>7} {'mean ms':>8} {'sd ms':>6} {'p99 ms':>7} {'mean vs 0':>9} {'sd vs 0':>8} "
          f"{'p99 vs 0':>8} {'0-viewer p99 spread':>20}")
    for rig in a.rigs.split(","):
        base = [s for r, v, _, s, _ in rows if r == rig and v == 0]
        med = lambda ss, k: statistics.median(x[k] for x in ss)  # noqa: E731
        spread = max(x["p99"] for x in base) / min(x["p99"] for x in base) - 1 if base else float("nan")
        for nv in counts:
            ss = [s for r, v, _, s, _ in rows if r == rig and v == nv]
            print(f"{rig:<9} {nv:>7} {med(ss, 'mean'):>8.3f} {med(ss, 'sd'):>6.3f} {med(ss, 'p99'):>7.2f} "
                  f"{(med(ss, 'mean') / med(base, 'mean') - 1) * 100:>+8.2f}% {(med(ss, 'sd') / med(base, 'sd') - 1) * 100:>+7.1f}% "
                  f"{(med(ss, 'p99') / med(base, 'p99') - 1) * 100:>+7.1f}% {spread * 100:>19.1f}%")
    print(f"\n{len(rows)} runs in {time.monotonic() - t0:.0f} s")


if __name__ == "__main__":
    main()
