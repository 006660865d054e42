"""``ankle-ocp progress ID``: one self-contained HTML page of a patient's course over the visits.

One picture (matplotlib, embedded as an SVG data URI, no external resource, like the report's PNGs) of six
panels: the ROM in force at each visit (DF, PF, INV, EV), the therapy dose (repetitions done,
minutes of exercise), the four axis angles with their 95 % cones as bands, the tracking RMS and
peak, the closest the foot came to the envelope's limit. Then a table of the visits, each figure
traceable to the files of the record (visit folder, model hash).
"""
from __future__ import annotations

import base64
import datetime as dt
import io
import math

import numpy as np

from ankle_ocp import __version__
from ankle_ocp.app.record.api import PatientInfo, VisitRow
from ankle_ocp.app.report import figures
from ankle_ocp.app.report.html import CSS, esc, num, table

ROM_COLORS = {"DF": "#c0392b", "PF": "#e67e22", "INV": "#1f5fa8", "EV": "#16a085"}


def _x(visits: list[VisitRow]) -> tuple[np.ndarray, list[str]]:
    return np.array([v.number for v in visits], float), [f"{v.number}\n{v.date:%d %b}" for v in visits]


def _rom_panel(ax, visits, x) -> None:
    for k, attr in (("DF", "df"), ("PF", "pf"), ("INV", "inv"), ("EV", "ev")):
        y = np.array([getattr(v.rom, attr) if v.rom is not None else math.nan for v in visits])
        ax.plot(x, y, "o-", color=ROM_COLORS[k], label=k)
    ax.set_ylabel("range of motion (deg)")
    ax.set_title("Range of motion at each visit")
    ax.legend(ncol=4, loc="lower right")
    ax.set_ylim(bottom=0)


def _dose_panel(ax, visits, x) -> None:
    reps, mins = [v.reps for v in visits], [v.exercise_min for v in visits]
    ax.bar(x - .18, reps, width=.36, color="#5b7fa6", label="repetitions done")
    ax.set_ylabel("repetitions")
    ax.set_ylim(0, 1.45 * max(max(reps), 1))
    ax2 = ax.twinx()
    ax2.bar(x + .18, mins, width=.36, color="#9bbf6a", label="minutes of exercise")
    ax2.set_ylabel("minutes")
    ax2.set_ylim(0, 1.45 * max(max(mins), 0.1))
    ax2.spines["right"].set_visible(True)
    ax.set_title("Therapy dose per visit")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper center", ncol=2)


def _axis_panel(ax, visits, x, j: int) -> None:
    key = ("ttj", "stj")[j]
    names = (("θz elevation", "θy azimuth"), ("φz elevation", "φy azimuth"))[j]
    color = figures.AXIS_COLORS[key]
    for k, (label, style) in enumerate(zip(names, ("o-", "s--"))):
        y = np.array([v.model.angles_deg[2 * j + k] if v.model else math.nan for v in visits])
        c = np.array([(v.model.ci95_deg[j] or math.nan) if v.model else math.nan for v in visits])
        mean = float(np.nanmean(y)) if np.isfinite(y).any() else math.nan
        ax.plot(x, y - mean, style, color=color, alpha=1.0 if k == 0 else .7, label=f"{label} (mean {mean:.2f}°)")
        ax.fill_between(x, y - mean - c, y - mean + c, color=color, alpha=.12 if k == 0 else .07, linewidth=0)
    ax.axhline(0, color="#8a8f98", lw=.8)
    ax.set_title(f"{figures.AXIS_NAMES[key]}: each angle about its mean, band = 95 % cone")
    ax.set_ylabel("deg from the mean")
    ax.legend(loc="upper right", fontsize=8)


def _tracking_panel(ax, visits, x) -> None:
    rms = np.array([v.rms_tracking_deg if v.rms_tracking_deg is not None else math.nan for v in visits])
    peak = np.array([v.peak_tracking_deg if v.peak_tracking_deg is not None else math.nan for v in visits])
    ax.plot(x, rms, "o-", color="#34495e", label="RMS")
    ax.plot(x, peak, "^--", color="#7f8c8d", label="peak")
    ax.set_title("Tracking error of the runs")
    ax.set_ylabel("deg")
    ax.set_ylim(bottom=0)
    ax.legend()


def _envelope_panel(ax, visits, x) -> None:
    near = np.array([-v.closest_past_deg if v.closest_past_deg is not None else math.nan for v in visits])
    ax.bar(x, near, color=["#b03a2e" if n < 0 else "#1e7d32" for n in near])
    ax.axhline(0, color="#b03a2e", lw=1)
    ax.set_title("Closest approach to the ROM limit in the runs (measured)")
    ax.set_ylabel("deg inside the limit")


def course_figure(visits: list[VisitRow]) -> bytes:
    """The six panels of the page in one SVG picture (one figure: drawing is most of the command's time)."""
    import matplotlib  # local import: matplotlib is heavy, loaded only to draw
    fig = figures.figure(figsize=(11.4, 10.2))
    axs = fig.subplots(3, 2)
    fig.subplots_adjust(left=.065, right=.935, top=.965, bottom=.06, hspace=.55, wspace=.32)
    x, labels = _x(visits)
    _rom_panel(axs[0, 0], visits, x)
    _dose_panel(axs[0, 1], visits, x)
    _axis_panel(axs[1, 0], visits, x, 0)
    _axis_panel(axs[1, 1], visits, x, 1)
    _tracking_panel(axs[2, 0], visits, x)
    _envelope_panel(axs[2, 1], visits, x)
    for ax in axs.flat:
        ax.set_xticks(x, labels, fontsize=7.5 if len(x) > 6 else 9)
        ax.grid(alpha=.3)
        ax.set_xlabel("visit")
    buf = io.BytesIO()
    with matplotlib.rc_context({"svg.fonttype": "none"}):   # text as text: half the time of a PNG, sharp at any zoom
        fig.savefig(buf, format="svg")
    return buf.getvalue()


def build_progress(patient: PatientInfo, visits: list[VisitRow], record: str) -> str:
    """The progress page as one HTML string."""
    rom = patient.rom
    head = [["Patient id (pseudonymous)", esc(patient.pid)], ["Foot", esc(patient.side)],
            ["Visits", esc(len(visits))],
            ["Current ROM (record)", esc("-" if rom is None else f"DF {rom.df:g} / PF {rom.pf:g} / INV {rom.inv:g} / "
                                             f"EV {rom.ev:g} deg")],
            ["Record", f"<code>{esc(record)}</code>"],
            ["Made by", esc(f"ankle-ocp {__version__}, {dt.datetime.now():%Y-%m-%d %H:%M}")]]
    parts = [f"<h1>Progress &mdash; patient {esc(patient.pid)}, {esc(patient.side)} foot</h1>",
             '<p class="note">The course of therapy over the visits in the patient record: range of motion, the '
             "identified ankle axes with their 95 % confidence cones, the therapy dose and how well the rig followed "
             "the plans.</p>", table(["", ""], head, cls="meta")]
    if not visits:
        parts.append('<div class="notrun">No visits in the record yet: <code>ankle-ocp db import DIR --patient '
                     f"{esc(patient.pid)}</code> registers a session folder.</div>")
    else:
        svg = base64.b64encode(course_figure(visits)).decode("ascii")
        parts += ['<h2 id="course">1. The course of therapy</h2>',
                  f'<img alt="range of motion, dose, axes with cones, tracking and the envelope per visit" '
                  f'src="data:image/svg+xml;base64,{svg}">',
                  '<p class="note">Top: the ROM measured at each visit and the therapy done (repetitions, minutes of '
                  "exercise). Middle: the identified axes, angles as in the session report (θz, φz elevation above the "
                  "transverse plane; θy, φy azimuth of the transverse projection from the foot's long axis; right-foot "
                  "anatomical frame), each drawn about its mean over the visits (the mean in the legend), the band the 95 % cone half-angle. Bottom: how well the rig followed the plans, "
                  "and how close the foot came to the ROM limit of the run's envelope (measured).</p>",
                  '<h2 id="visits">2. Visits</h2>', _visit_table(visits)]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>ankle-ocp progress: {esc(patient.pid)}</title><style>{CSS}</style></head><body><main>\n"
            + "\n".join(parts) + "\n</main></body></html>\n")


def _visit_table(visits: list[VisitRow]) -> str:
    rows = []
    for v in visits:
        r = v.rom
        m = v.model
        rows.append([esc(v.number), esc(f"{v.date:%Y-%m-%d}"),
                     esc("-" if r is None else f"{r.df:g}/{r.pf:g}/{r.inv:g}/{r.ev:g}"),
                     esc("-" if m is None else f"{m.angles_deg[0]:.2f}, {m.angles_deg[1]:.2f}"),
                     num(m.ci95_deg[0] if m else None, 2, "°"),
                     esc("-" if m is None else f"{m.angles_deg[2]:.2f}, {m.angles_deg[3]:.2f}"),
                     num(m.ci95_deg[1] if m else None, 2, "°"),
                     esc(v.acquisitions), esc(v.reps), num(v.exercise_min, 1),
                     num(v.rms_tracking_deg, 3, "°"), num(None if v.closest_past_deg is None else -v.closest_past_deg, 2, "°"),
                     esc(", ".join(v.outcomes) or "-"),
                     _refinements(v.refinements),
                     f"<code>{esc(m.model_hash[7:19]) if m else '-'}</code>"])
    return table(["visit", "date", "ROM DF/PF/INV/EV", "TTJ θz, θy", "cone", "STJ φz, φy", "cone", "acq.", "reps",
                  "min", "tracking RMS", "inside limit", "runs", "run refinements", "model hash"], rows,
                 numeric={4, 6, 8, 9, 10, 11})


def _refinements(verdicts: tuple[str, ...]) -> str:
    """Each run's refinement of the model: accepted (the visit's model), or flagged for the clinician."""
    if not verdicts:
        return "-"
    return ", ".join(esc(v) if v == "accepted" else f'<strong class="flag">{esc(v)}: flagged, not used</strong>'
                     for v in verdicts)
