"""Does a browser slow the control loop? The same plan run through the console (``ankle-ocp serve``
in a subprocess) on the twin and on the emulator, with 0 and 3 live viewers connected (WebSocket
clients reading every message), and the tick timing read from the run log: the interval between
plan ticks (mean, sd, 99th percentile, max) and the change of the mean and p99 against 0 viewers.

    .venv/bin/python benchmarks/console_ticks.py [--rigs sim,emulator] [--viewers 0,3] [--repeats 1]
"""
from __future__ import annotations

import argparse
import asyncio
import re
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ankle_ocp.app.console.adapter import plan_visit, save_protocol          # noqa: E402
from ankle_ocp.app.console.store import ConsoleStore                          # noqa: E402
from ankle_ocp.formats.runlog import read_run_log                             # noqa: E402
from ankle_ocp.rom import Rom                                                 # noqa: E402
from tests.app.console.conftest import start_server, write_visit_model        # noqa: E402
from trajectories.protocol import Protocol                                    # noqa: E402

PROTOCOL = {"rest_s": 1.0, "rom_deg": {"df": 20, "pf": 40, "inv": 30, "ev": 15},
            "exercise": [{"kind": "dfpf", "df_deg": 12, "pf_deg": 20, "reps": 3, "max_speed_dps": 20},
                         {"kind": "inev", "inv_deg": 12, "ev_deg": 8, "reps": 3, "max_speed_dps": 15}]}


def prepare(tmp: Path) -> None:
    store = ConsoleStore(tmp / "store")
    store.ensure()
    store.add_patient("P0001", "right", Rom(20, 40, 30, 15))
    store.new_visit("P0001")
    write_visit_model(store.root, "P0001", 1)
    path = store.protocol_path("P0001", "bench")
    save_protocol(Protocol.from_dict(PROTOCOL), path, ["benchmark"])
    plan_visit(store.visit_dir("P0001", 1) / "model.json", path, store.visit_dir("P0001", 1))


async def one_run(url: str, n_viewers: int) -> str:
    host = url.split("//")[1].rstrip("/")
    async with httpx.AsyncClient(base_url=url) as http:
        html = (await http.get("/patients/P0001/visits/1")).text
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
        r = await post("/api/run", {"pid": "P0001", "visit": 1, "plan_id": plan_id})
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
        return m["what"].split("(")[1].rstrip(")")


def timing(log: Path) -> dict:
    lg = read_run_log(log)
    t = np.asarray(lg["t_s"], float)[np.asarray(lg["phase"]) == "plan"]
    d = np.diff(t) * 1000
    return {"n": len(d), "mean": d.mean(), "sd": d.std(), "p99": np.percentile(d, 99), "max": d.max()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", default="sim,emulator")
    ap.add_argument("--viewers", default="0,3")
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    rows = []
    for rig in a.rigs.split(","):
        for rep in range(a.repeats):
            for nv in (int(x) for x in a.viewers.split(",")):
                tmp = Path(tempfile.mkdtemp(prefix="console-ticks-"))
                prepare(tmp)
                server = start_server(tmp, rig=rig)
                try:
                    name = asyncio.run(one_run(server.url, nv))
                finally:
                    server.stop()
                rows.append((rig, nv, rep, timing(tmp / "store" / "P0001" / "visit-1" / name)))
    print(f"{'rig':<9} {'viewers':>7} {'rep':>3} {'ticks':>6} {'mean ms':>8} {'sd ms':>6} {'p99 ms':>7} {'max ms':>7} "
          f"{'mean vs 0':>9} {'p99 vs 0':>8}")
    for rig, nv, rep, s in rows:
        base = next(b for r, v, k, b in rows if r == rig and v == 0 and k == rep)
        print(f"{rig:<9} {nv:>7} {rep:>3} {s['n']:>6} {s['mean']:>8.3f} {s['sd']:>6.3f} {s['p99']:>7.2f} {s['max']:>7.2f} "
              f"{(s['mean'] / base['mean'] - 1) * 100:>+8.2f}% {(s['p99'] / base['p99'] - 1) * 100:>+7.1f}%")


if __name__ == "__main__":
    main()
