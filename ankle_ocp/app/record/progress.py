"""``ankle-ocp progress ID``: one self-contained HTML page of a patient's course over the visits.

Plots (matplotlib, embedded as PNG like the session report, no external resource): the ROM in
force at each visit (DF, PF, INV, EV), the four axis angles with their 95 % cones as bands, the
therapy dose (repetitions done, minutes of exercise) and the run quality (tracking RMS and peak,
the closest the foot came to the envelope's limit). Then a table of the visits, each figure
traceable to the files of the record (visit folder, model hash).
"""
from __future__ import annotations

import datetime as dt
import math

import numpy as np

from ankle_ocp import __version__
from ankle_ocp.app.record.api import PatientInfo, VisitRow
from ankle_ocp.app.report import figures
from ankle_ocp.app.report.html import CSS, esc, img, num, table

ROM_COLORS = {"DF": "#c0392b", "PF": "#e67e22", "INV": "#1f5fa8", "EV": "#16a085"}


def _x(visits: list[VisitRow]) -> tuple[np.ndarray, list[str]]:
    return np.array([v.number for v in visits], float), [f"{v.number}\n{v.date:%d %b}" for v in visits]


def rom_figure(visits: list[VisitRow]) -> bytes:
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(7.2, 3.4), constrained_layout=True)
    x, labels = _x(visits)
    for k, attr in (("DF", "df"), ("PF", "pf"), ("INV", "inv"), ("EV", "ev")):
        y = np.array([getattr(v.rom, attr) if v.rom is not None else math.nan for v in visits])
        ax.plot(x, y, "o-", color=ROM_COLORS[k], label=k)
    ax.set_xticks(x, labels)
    ax.set_ylabel("range of motion (deg)")
    ax.set_title("Range of motion at each visit")
    ax.legend(ncol=4, loc="upper left")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=.3)
    return figures.png_bytes(fig)


def axes_figure(visits: list[VisitRow]) -> bytes:
    plt = figures.pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(9.6, 3.4), constrained_layout=True)
    x, labels = _x(visits)
    names = (("TTJ (tibiotalar)", 0, ("θz elevation", "θy azimuth"), figures.AXIS_COLORS["ttj"]),
             ("STJ (subtalar)", 1, ("φz elevation", "φy azimuth"), figures.AXIS_COLORS["stj"]))
    for ax, (title, j, angle_names, color) in zip(axs, names):
        for k, (label, style) in enumerate(zip(angle_names, ("o-", "s--"))):
            y = np.array([v.model.angles_deg[2 * j + k] if v.model else math.nan for v in visits])
            c = np.array([(v.model.ci95_deg[j] or math.nan) if v.model else math.nan for v in visits])
            ax.plot(x, y, style, color=color, alpha=1.0 if k == 0 else .7, label=label)
            ax.fill_between(x, y - c, y + c, color=color, alpha=.12 if k == 0 else .07, linewidth=0)
        ax.set_xticks(x, labels)
        ax.set_title(f"{title}: angles, band = 95 % cone")
        ax.set_ylabel("deg")
        ax.legend(loc="best")
        ax.grid(alpha=.3)
    return figures.png_bytes(fig)


def dose_figure(visits: list[VisitRow]) -> bytes:
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(7.2, 3.2), constrained_layout=True)
    x, labels = _x(visits)
    ax.bar(x - .18, [v.reps for v in visits], width=.36, color="#5b7fa6", label="repetitions done")
    ax.set_ylabel("repetitions")
    ax2 = ax.twinx()
    ax2.bar(x + .18, [v.exercise_min for v in visits], width=.36, color="#9bbf6a", label="minutes of exercise")
    ax2.set_ylabel("minutes")
    ax.set_xticks(x, labels)
    ax.set_title("Therapy dose per visit")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left")
    return figures.png_bytes(fig)


def quality_figure(visits: list[VisitRow]) -> bytes:
    plt = figures.pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(9.6, 3.2), constrained_layout=True)
    x, labels = _x(visits)
    rms = np.array([v.rms_tracking_deg if v.rms_tracking_deg is not None else math.nan for v in visits])
    peak = np.array([v.peak_tracking_deg if v.peak_tracking_deg is not None else math.nan for v in visits])
    axs[0].plot(x, rms, "o-", color="#34495e", label="RMS")
    axs[0].plot(x, peak, "^--", color="#7f8c8d", label="peak")
    axs[0].set_title("Tracking error of the runs")
    axs[0].set_ylabel("deg")
    axs[0].legend()
    near = np.array([-v.closest_past_deg if v.closest_past_deg is not None else math.nan for v in visits])
    axs[1].bar(x, near, color=["#1e7d32" if not (n < 0) else "#b03a2e" for n in near])
    axs[1].axhline(0, color="#b03a2e", lw=1)
    axs[1].set_title("Closest approach to the ROM limit (measured)")
    axs[1].set_ylabel("deg inside the limit")
    for ax in axs:
        ax.set_xticks(x, labels)
        ax.grid(alpha=.3)
    return figures.png_bytes(fig)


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
        parts += ['<h2 id="rom">1. Range of motion</h2>', img(rom_figure(visits), "range of motion per visit"),
                  '<h2 id="axes">2. Ankle axes</h2>', img(axes_figure(visits), "axis angles per visit with 95 % cones"),
                  '<p class="note">Angles as in the session report: θz, φz elevation above the transverse plane; θy, φy '
                  "azimuth of the transverse projection from the foot's long axis (right-foot anatomical frame). The "
                  "band is the 95 % cone half-angle of each axis.</p>",
                  '<h2 id="dose">3. Therapy dose</h2>', img(dose_figure(visits), "repetitions and minutes per visit"),
                  '<h2 id="quality">4. Run quality</h2>', img(quality_figure(visits), "tracking error and envelope"),
                  '<h2 id="visits">5. Visits</h2>', _visit_table(visits)]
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
                     f"<code>{esc(m.model_hash[7:19]) if m else '-'}</code>"])
    return table(["visit", "date", "ROM DF/PF/INV/EV", "TTJ θz, θy", "cone", "STJ φz, φy", "cone", "acq.", "reps",
                  "min", "tracking RMS", "inside limit", "runs", "model hash"], rows, numeric={4, 6, 8, 9, 10, 11})
