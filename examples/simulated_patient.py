"""A simulated patient over eight weekly visits whose range of motion improves visit by visit, in a
patient record, and its progress page: the evidence picture of issue 29.

Each visit on the digital twin, as a clinic would do it: the ROM measured that day (here: the
twin's foot ROM, 1-2 deg beyond what is entered, improving week by week), ``ankle-ocp session``
inside that ROM, a protocol whose targets are 80 % of it (capped within the rig's reach), ``plan``, ``run`` (the twin's foot
resists beyond its ROM), then the folder registered as the visit with that ROM and date;
finally ``ankle-ocp progress`` and, with Debian's chromium, a PNG of the page.

    .venv/bin/python examples/simulated_patient.py --out DIR [--visits 8] [--reps 3]

Writes DIR/record.sqlite (+ store), DIR/visit-N/ session folders, DIR/progress.html and
DIR/progress.png. About a minute per visit on the simulated clock.
"""
from __future__ import annotations

import argparse
import datetime as dt
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PID = "P0029"
SIDE = "right"
AXES = "12,77,40,25"                   # the twin's hidden axes (deg): the same foot every week
FIRST = (12.0, 30.0, 18.0, 9.0)        # ROM at the first visit (DF, PF, INV, EV), after an ankle sprain
LAST = (20.0, 46.0, 32.0, 15.0)         # at the eighth


def rom_at(k: int, n: int) -> tuple[float, ...]:
    """The ROM measured at visit k of n: most of the gain early, as in rehabilitation."""
    g = (1 - 0.72 ** (k - 1)) / (1 - 0.72 ** (n - 1)) if n > 1 else 1.0
    return tuple(round(a + (b - a) * g, 1) for a, b in zip(FIRST, LAST))


#: the exercises' end points stop here whatever the ROM (DF, PF, INV, EV; deg): the rig's ±35° gimbal range
TARGET_CAP = (16.0, 32.0, 24.0, 12.0)


def protocol(rom: tuple[float, ...], reps: int) -> str:
    df, pf, inv, ev = rom
    cap = dict(zip(("df", "pf", "inv", "ev"), TARGET_CAP))
    t = lambda x, k: round(min(0.8 * x, cap[k]), 1)   # noqa: E731  (targets 80 % of the ROM, capped)
    return f"""# visit protocol: targets 80 % of the ROM measured today (at most {TARGET_CAP} deg)
rest_s = 2

[rom_deg]
df = {df}
pf = {pf}
inv = {inv}
ev = {ev}

[[exercise]]
kind = "dfpf"
df_deg = {t(df, "df")}
pf_deg = {t(pf, "pf")}
reps = {reps}
max_speed_dps = 15
hold_s = 1

[[exercise]]
kind = "inev"
inv_deg = {t(inv, "inv")}
ev_deg = {t(ev, "ev")}
reps = {reps}
max_speed_dps = 12
hold_s = 1
"""


def ankle(*args, env) -> None:
    cmd = [sys.executable, "-m", "ankle_ocp", *map(str, args)]
    print("$ ankle-ocp " + " ".join(map(str, args)), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)


def screenshot(html: Path, png: Path) -> bool:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        print("no chromium here (apt-get install chromium): no PNG made")
        return False
    subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    "--window-size=1240,1800", f"--screenshot={png}", html.resolve().as_uri()],
                   check=True, capture_output=True, timeout=120)
    return png.is_file()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--visits", type=int, default=8)
    ap.add_argument("--reps", type=int, default=3, help="repetitions of each exercise per visit")
    args = ap.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ANKLE_OCP_STATE_DIR=str(out / "rig-state"), ANKLE_OCP_DB=str(out / "record.sqlite"),
               OPENBLAS_NUM_THREADS="1")
    first = rom_at(1, args.visits)
    start = dt.date(2026, 10, 5)
    ankle("patient", "add", PID, "--side", SIDE, "--rom", ",".join(map(str, first)), "--date", str(start),
          "--notes", "simulated: lateral ankle sprain, weekly visits", env=env)
    for k in range(1, args.visits + 1):
        rom = rom_at(k, args.visits)
        foot = ",".join(f"{x + 1.5:g}" for x in rom)        # the twin's true ROM, a little beyond the measured
        rtext = ",".join(map(str, rom))
        d = out / f"visit-{k}"
        ankle("session", "--rig", "sim", "--sim-fast", "--sim-axes", AXES, "--side", SIDE, "--rom", rtext,
              "--patient-id", PID, "--home", "--confirm", "--out", f"{d}/", env=env)
        (d / "protocol.toml").write_text(protocol(rom, args.reps))
        ankle("plan", d, "--quiet", env=env)
        ankle("run", d, "--rig", "sim", "--sim-fast", "--sim-axes", AXES, "--side", SIDE, "--sim-rom", foot,
              "--home", "--confirm", env=env)
        ankle("db", "import", d, "--patient", PID, "--rom", rtext, "--date", str(start + dt.timedelta(weeks=k - 1)),
              env=env)
    ankle("patient", "show", PID, env=env)
    ankle("progress", PID, "--out", out / "progress.html", "--force", env=env)
    ankle("db", "check", env=env)
    if screenshot(out / "progress.html", out / "progress.png"):
        print(f"wrote {out / 'progress.html'} and {out / 'progress.png'}")


if __name__ == "__main__":
    main()
