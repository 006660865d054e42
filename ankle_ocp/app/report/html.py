"""Assemble the self-contained HTML report of a session folder.

Everything is inline: CSS in a ``<style>`` element, pictures as base64 PNG ``data:`` URIs, no
scripts, fonts, links or any other external resource, so the file opens offline and can be mailed
or archived as it is. Sections whose files are missing say "not run yet" and how to run them.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import math
from typing import Any

import numpy as np

from ankle_ocp import __version__, kinematics as kin
from ankle_ocp.anatomy import REFERENCES, clinical_angles
from ankle_ocp.app.report import figures
from ankle_ocp.app.session_folder import FILES, SessionFolder
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.csvtext import parse_comments
from ankle_ocp.formats.runlog import current_limit_a
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import axis_angle_between_deg, check_compatibility

PAPER_REFERENCE = ("Arefi M, Ghasemi R, Sadigh MJ, Javanshir I. Non-invasive determination of ankle rotation "
                   "axes using a robotic gyroscopic mechanism. Journal of Modeling in Engineering "
                   "2023;21(75):193-204. doi 10.22075/jme.2023.29873.2405")
#: literature mean directions drawn as "typical" (anatomical right-foot frame)
TYPICAL_DEG = {"stj_incl": 42.0, "stj_dev": 23.0, "ttj_front": 7.3, "ttj_trans": 6.0}

CSS = """
body{font-family:-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;color:#1f2d3d;margin:0;background:#f6f7f9}
main{max-width:1180px;margin:0 auto;padding:18px 28px 40px;background:#fff}
h1{font-size:1.55em;margin:.3em 0 .2em}
h2{font-size:1.25em;border-bottom:2px solid #dde3ea;padding-bottom:.2em;margin-top:1.6em}
h3{font-size:1.05em;margin:1.1em 0 .4em}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:.92em}
th,td{border:1px solid #dde3ea;padding:4px 9px;text-align:left;vertical-align:top}
th{background:#f0f3f7;font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;height:auto;display:block;margin:.6em 0}
.meta td:first-child{color:#5a6572}
.ok{color:#1e7d32;font-weight:600}
.missing{color:#8a6d00;font-weight:600}
.flag{color:#b03a2e;font-weight:600}
.warn{background:#fff4e5;border-left:4px solid #e69500;padding:8px 12px;margin:.8em 0}
.notrun{background:#f4f6f8;border:1px dashed #b8c2cc;padding:10px 14px;color:#4a5563}
.note{color:#5a6572;font-size:.9em}
code,pre{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.88em}
pre{background:#f4f6f8;padding:8px 10px;overflow-x:auto}
ol.refs li{margin-bottom:.3em}
"""


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def num(x: Any, nd: int = 2, unit: str = "") -> str:
    if x is None:
        return "–"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return esc(x)
    if not math.isfinite(v):
        return esc(x)
    return f"{v:.{nd}f}{unit}"


def img(png: bytes, alt: str) -> str:
    return f'<img alt="{esc(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def table(head: list[str], rows: list[list[str]], cls: str = "", numeric: set[int] | None = None) -> str:
    numeric = numeric or set()
    h = "".join(f"<th>{esc(c)}</th>" for c in head)
    thead = f"<thead><tr>{h}</tr></thead>" if any(head) else ""
    body = []
    for r in rows:
        body.append("<tr>" + "".join(f'<td class="num">{c}</td>' if i in numeric else f"<td>{c}</td>"
                                     for i, c in enumerate(r)) + "</tr>")
    return f'<table class="{cls}">{thead}<tbody>{"".join(body)}</tbody></table>'


def not_run(what: str, file: str, how: str) -> str:
    return (f'<div class="notrun"><b>Not run yet</b>: {esc(what)} &mdash; no <code>{esc(file)}</code> in this folder. '
            f"To make it: <code>{esc(how)}</code></div>")


# --------------------------------------------------------------------------------------------
# Data gathered from the folder
# --------------------------------------------------------------------------------------------
def _axis(tz: float, ty: float) -> np.ndarray:
    return np.asarray(kin.axis_from_angles(math.radians(tz), math.radians(ty)), float)


def _typical_axes() -> tuple[np.ndarray, np.ndarray]:
    t = TYPICAL_DEG
    T = np.array([math.tan(math.radians(t["ttj_trans"])), math.tan(math.radians(t["ttj_front"])), -1.0])
    i, d = math.radians(t["stj_incl"]), math.radians(t["stj_dev"])
    S = np.array([math.cos(i) * math.cos(d), math.sin(i), -math.cos(i) * math.sin(d)])
    return T / np.linalg.norm(T), S / np.linalg.norm(S)


def _clinical_rows(model, truth_axes: tuple[np.ndarray, np.ndarray] | None) -> list[dict]:
    T, S = model.ttj_axis(), model.stj_axis()
    angs = clinical_angles(T, S)
    refs = list(REFERENCES)
    rows = []
    ci = {"ttj": model.ttj_ci95_deg, "stj": model.stj_ci95_deg}
    truth = clinical_angles(*truth_axes) if truth_axes is not None else None
    for i, a in enumerate(angs):
        key = "stj" if a.name.startswith("subtalar") else "ttj"
        lo = hi = a.value_deg
        c = ci[key]
        if c and math.isfinite(c) and c > 0:
            dirs = figures.cone_directions(T if key == "ttj" else S, c)
            vals = []
            for d in dirs:
                aa = clinical_angles(d, S) if key == "ttj" else clinical_angles(T, d)
                vals.append(aa[i].value_deg)
            lo, hi = min(vals + [a.value_deg]), max(vals + [a.value_deg])
        rows.append({"name": a.name, "value_deg": a.value_deg, "mean_deg": a.mean_deg, "sd_deg": a.sd_deg,
                     "low_deg": a.low_deg, "high_deg": a.high_deg, "z": a.z_score(), "flag": a.flag(),
                     "reference": a.reference, "ref_no": refs.index(a.reference) + 1 if a.reference in refs else "?",
                     "cone_low_deg": lo, "cone_high_deg": hi, "axis": key,
                     "truth_deg": truth[i].value_deg if truth is not None else None})
    return rows


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------
def _header(folder: SessionFolder, mdict: dict | None, session, warnings: list[str]) -> str:
    meta = session.header.fields if session is not None else {}
    md = mdict or {}
    side = md.get("side") or meta.get("side") or "unknown"
    pid = md.get("patient_id") or meta.get("patient_id") or "anonymous"
    rows = [
        ["Patient id (pseudonymous)", esc(pid)],
        ["Foot", esc(side)],
        ["Identified on", esc(md.get("date", "–"))],
        ["Rig", esc(md.get("rig_id") or meta.get("rig_id") or "unknown")],
        ["Model made by", esc(md.get("software_version", "–"))],
        ["Report made by", esc(f"ankle-ocp {__version__}, {_dt.datetime.now().strftime('%Y-%m-%d %H:%M')}")],
        ["Session folder", f"<code>{esc(folder.root.resolve())}</code>"],
    ]
    out = [f"<h1>Ankle axes and therapy report &mdash; patient {esc(pid)}, {esc(side)} foot</h1>",
           '<p class="note">The tibiotalar (TTJ) and subtalar (STJ) rotation axes identified on the gyroscopic rig, '
           "the therapy planned about them and how the rig carried it out.</p>",
           table(["", ""], rows, cls="meta")]
    for w in warnings:
        out.append(f'<div class="warn"><b>Warning:</b> {esc(w)}</div>')
    st = []
    for s in folder.stages():
        st.append([esc(s["stage"]), f"<code>{esc(s['file'])}</code>",
                   '<span class="ok">done</span>' if s["present"] else '<span class="missing">not run yet</span>'])
    out.append("<h3>Stages in this folder</h3>" + table(["stage", "file", "status"], st))
    return "\n".join(out)


def _axes_section(folder: SessionFolder, model, mdict: dict, truth) -> str:
    out = ['<h2 id="axes">1. Identified axes</h2>']
    tz, ty, pz, py = model.theta_z_deg, model.theta_y_deg, model.phi_z_deg, model.phi_y_deg
    truth_axes = None
    rows = []
    head = ["axis", "elevation (θz / φz)", "azimuth (θy / φy)", "95 % cone half-angle", "sd"]
    if truth is not None:
        head += ["simulated truth", "error"]
        t = truth[0]
        truth_axes = (_axis(t[0], t[1]), _axis(t[2], t[3]))
    for key, name, a, b, ci in (("ttj", "TTJ (tibiotalar)", tz, ty, model.ttj_ci95_deg),
                                ("stj", "STJ (subtalar)", pz, py, model.stj_ci95_deg)):
        sd = (mdict.get(key) or {}).get("sd_deg")
        r = [esc(name), num(a, 2, "°"), num(b, 2, "°"), num(ci, 2, "°"), num(sd, 2, "°")]
        if truth_axes is not None:
            t = truth[0][:2] if key == "ttj" else truth[0][2:]
            u = model.ttj_axis() if key == "ttj" else model.stj_axis()
            err = axis_angle_between_deg(u, truth_axes[0] if key == "ttj" else truth_axes[1])
            r += [f"{t[0]:g}°, {t[1]:g}°", num(err, 2, "°")]
        rows.append(r)
    out.append(table(head, rows, numeric={1, 2, 3, 4, 6}))
    out += _per_session(mdict, model)
    out.append('<p class="note">Angles as in the paper (eqs. 1-2), in the anatomical frame of a right foot (X anterior, '
               "Y up, Z lateral; a left foot is mirrored into it). θz, φz: angle of the axis above the transverse (X-Z) "
               "plane; θy, φy: angle of its transverse projection from the foot's long axis. The cone half-angle is the "
               "95 % confidence bound on the direction of each axis.</p>")

    pos = mdict.get("positions") or {}
    heel = np.zeros(3)
    if pos.get("ttj_line") and pos.get("stj_line"):
        pt = np.array(pos["ttj_line"]["point_mm"], float)
        ps = np.array(pos["stj_line"]["point_mm"], float)
        if pos.get("heel_neutral_mm") is not None:
            heel = np.array(pos["heel_neutral_mm"], float)
        where = (f"Axis lines through the identified hinge points: TTJ through ({', '.join(f'{v:.1f}' for v in pt)}) mm, "
                 f"STJ through ({', '.join(f'{v:.1f}' for v in ps)}) mm (points nearest the heel"
                 + (f"; chain length L1 + L2 = {pos['chain_length_mm']:.1f} mm ≤ d = {pos.get('d_mm', 75):g} mm" if "chain_length_mm" in pos else "")
                 + ").")
    elif model.positions is not None:
        ab, bc, _ = model.positions.as_arrays()
        pt, ps = ab, ab + bc
        where = "Axis lines through the identified hinge points b and c."
    else:
        pt, ps = np.array([0.0, 75.0, 0.0]), np.array([0.0, 45.0, 0.0])
        where = ("Only the directions were identified (the session had no heel positions): the axes are drawn through "
                 "typical hinge points 75 mm and 45 mm above the heel.")
    T_typ, S_typ = _typical_axes()
    drawings = [figures.AxisDrawing("ttj", pt, model.ttj_axis(), model.ttj_ci95_deg, T_typ,
                                    truth_axes[0] if truth_axes else None),
                figures.AxisDrawing("stj", ps, model.stj_axis(), model.stj_ci95_deg, S_typ,
                                    truth_axes[1] if truth_axes else None)]
    png, k = figures.axes_figure(drawings, model.side, heel, title=f"{model.side.capitalize()} foot: identified axes")
    out.append(img(png, "identified TTJ and STJ axes with 95 % confidence cones in sagittal, frontal, transverse and oblique views"))
    out.append(f'<p class="note">{esc(where)} Foot and shank outline schematic (typical adult size). '
               + (f"The confidence cones are drawn {k} times wider than they are so that they can be seen." if k > 1 else "")
               + " Dashed: the typical axis direction from the literature, for comparison.</p>")
    return "\n".join(out), truth_axes


def _per_session(mdict: dict, model) -> list[str]:
    """With several sessions identified together: each one's own axes and cones beside the combined ones."""
    entries = mdict.get("sessions")
    if not isinstance(entries, list) or not entries:
        return []
    head = ["session", "samples", "TTJ (θz, θy)", "TTJ cone", "TTJ to combined", "STJ (φz, φy)", "STJ cone",
            "STJ to combined"]
    rows = []
    for e in entries:
        if not isinstance(e, dict):
            continue
        if "error" in e or not isinstance(e.get("ttj"), dict) or not isinstance(e.get("stj"), dict):
            rows.append([esc(e.get("source", "?")), esc(e.get("n_samples", "")),
                         f"not identifiable alone: {esc(e.get('error', 'no axes'))}", "", "", "", "", ""])
            continue
        t, s = e["ttj"], e["stj"]
        rows.append([esc(e.get("source", "?")), esc(e.get("n_samples", "")),
                     f"{num(t.get('theta_z_deg'), 2, '°')}, {num(t.get('theta_y_deg'), 2, '°')}",
                     num(t.get("ci95_deg"), 2, "°"), num(t.get("to_combined_deg"), 2, "°"),
                     f"{num(s.get('phi_z_deg'), 2, '°')}, {num(s.get('phi_y_deg'), 2, '°')}",
                     num(s.get("ci95_deg"), 2, "°"), num(s.get("to_combined_deg"), 2, "°")])
    rows.append(["combined", esc((mdict.get("fit") or {}).get("n_samples", "")),
                 f"{num(model.theta_z_deg, 2, '°')}, {num(model.theta_y_deg, 2, '°')}", num(model.ttj_ci95_deg, 2, "°"),
                 "", f"{num(model.phi_z_deg, 2, '°')}, {num(model.phi_y_deg, 2, '°')}", num(model.stj_ci95_deg, 2, "°"),
                 ""])
    return ['<h3 id="per-session">Session by session</h3>', table(head, rows, numeric={1, 3, 4, 6, 7}),
            '<p class="note">Each session identified on its own, in the order given to identify, then all together: '
            "how the axes and their 95 % cones moved from session to session.</p>"]


def _clinical_section(model, truth_axes) -> str:
    rows = _clinical_rows(model, truth_axes)
    out = ['<h2 id="clinical">2. The axes in clinical terms</h2>']
    trs = []
    for r in rows:
        flag = f'<span class="flag">{esc(r["flag"])}</span>' if r["flag"] else '<span class="ok">within the normal range</span>'
        tr = [esc(r["name"]), num(r["value_deg"], 1, "°"), f"{r['cone_low_deg']:.1f}° to {r['cone_high_deg']:.1f}°",
              f"{r['mean_deg']:g}° ± {r['sd_deg']:g}°", f"{r['low_deg']:g}° to {r['high_deg']:g}°", num(r["z"], 1),
              flag, f"[{r['ref_no']}]"]
        if truth_axes is not None:
            tr.insert(2, num(r["truth_deg"], 1, "°"))
        trs.append(tr)
    head = ["angle", "this patient", "over the 95 % cone", "normal (mean ± sd)", "observed range", "z", "assessment", "source"]
    if truth_axes is not None:
        head.insert(2, "simulated truth")
    out.append(table(head, trs, numeric={1, 5} if truth_axes is None else {1, 2, 6}))
    out.append(img(figures.clinical_figure(rows), "clinical angles against the normal ranges from the literature"))
    flags = [r["flag"] for r in rows if r["flag"]]
    if flags:
        out.append("<p><b>In plain words:</b> " + " ".join(esc(f[0].upper() + f[1:] + ".") for f in flags) +
                   " Deviated axes are linked to over-pronation or over-supination; the therapy below moves the foot "
                   "about this patient's own axes, not the textbook ones.</p>")
    else:
        out.append("<p><b>In plain words:</b> all four angles lie within the ranges observed in the literature.</p>")
    out.append('<p class="note">Subtalar inclination: angle of the STJ axis above the transverse plane; medial deviation: '
               "angle of its transverse projection from the foot's long axis towards medial. Tibiotalar frontal-plane "
               "inclination: angle of the TTJ axis' frontal projection from the medio-lateral line (positive: medial end up); "
               "transverse-plane rotation: angle of its transverse projection from the medio-lateral line (positive: medial "
               "end anterior). z: distance from the mean in standard deviations.</p>")
    return "\n".join(out)


def _fit_section(folder: SessionFolder, model, mdict: dict, session) -> str:
    fit = mdict.get("fit") or {}
    samples = mdict.get("samples") or []
    out = ['<h2 id="fit">3. Fit quality and identifiability</h2>']
    acq = fit.get("acquisitions")          # a joint fit: every record's rows (a sweep's thinned to distinct readings)
    n_rows = sum(a["rows_recorded"] for a in acq) if acq else (session.n if session is not None else None)
    ratio = fit.get("residual_variance_ratio")
    if ratio is None and fit.get("chi2") is not None and fit.get("dof"):
        ratio = fit["chi2"] / fit["dof"]
    rows = [
        ["samples used", f"{fit.get('n_samples', len(samples))}"
         + (f" of {n_rows} in {' + '.join(p.name for p in folder.session_files())}" if n_rows is not None else "")],
        ["estimator / solver", esc(f"{fit.get('estimator', '–')} / Ipopt {fit.get('solver_status', '–')}")],
        ["solve time", num(fit.get("solve_time_s"), 2, " s")],
        ["orientation residual, RMS per sample", num(fit.get("rms_residual"), 3, "°")],
    ]
    if fit.get("rms_position_residual_mm") is not None:
        rows.append(["heel position residual, RMS", num(fit["rms_position_residual_mm"], 3, " mm")])
    rows += [
        ["χ² / degrees of freedom", f"{num(fit.get('chi2'), 1)} / {fit.get('dof', '–')} = {num(ratio, 2)}"],
        ["TTJ direction, 95 % cone (sd)", f"{num(model.ttj_ci95_deg, 2, '°')} ({num((mdict.get('ttj') or {}).get('sd_deg'), 2, '°')})"],
        ["STJ direction, 95 % cone (sd)", f"{num(model.stj_ci95_deg, 2, '°')} ({num((mdict.get('stj') or {}).get('sd_deg'), 2, '°')})"],
    ]
    starts = fit.get("starts") or []
    if starts:
        ok = sum(1 for s in starts if str(s.get("status", "")).startswith("Solve"))
        rows.append(["global search", f"{ok} of {len(starts)} starts converged; best objective {num(fit.get('objective'), 3)}"])
    out.append(table(["", ""], rows, cls="meta"))
    words = []
    worst = max(c for c in (model.ttj_ci95_deg or 0, model.stj_ci95_deg or 0))
    if worst:
        words.append(f"Both axis directions are known to within {worst:.2f}° (95 %)"
                     + (", well below the 2° the paper reports for its physical rig." if worst < 2 else
                        "; that is coarse: more samples or larger gimbal excursions would narrow it." if worst > 5 else "."))
    if ratio is not None:
        dof = fit.get("dof")
        pval = None
        if fit.get("chi2") is not None and dof:
            from scipy.stats import chi2  # local import: scipy.stats takes ~0.35 s to load, for this p-value only
            pval = float(chi2.sf(float(fit["chi2"]), int(dof)))
        ptxt = f", p = {pval:.2g}" if pval is not None else ""
        if (pval is not None and pval < 0.01) or (pval is None and ratio > 2.0):
            words.append(f"χ²/dof = {ratio:.2f}{ptxt}: more misfit than the encoders' resolution explains (play in the "
                         "straps or gears, the foot slipping, or a joint that is not a simple hinge); the cones have been "
                         "widened by it, but check the setup.")
        else:
            words.append(f"χ²/dof = {ratio:.2f}{ptxt}: the misfit is what the encoders' resolution explains, so the "
                         "two-hinge model fits the data (the cones are scaled by the observed misfit).")
    if words:
        out.append("<p><b>In plain words:</b> " + esc(" ".join(words)) + "</p>")
    res = np.array([s.get("residual_deg", math.nan) for s in samples], float) if samples else np.array([])
    if res.size and np.all(np.isfinite(res)):
        psi = theta = None
        if session is not None and session.n == res.size:
            psi, theta = session.psi_deg, session.theta_deg
        out.append(img(figures.fit_figure(res, psi, theta, fit.get("rms_residual")), "per-sample residuals of the fit"))
        big = int(np.argmax(res))
        out.append(f'<p class="note">Largest misfit: sample {big + 1}, {res[big]:.3f}°. A single sample far above the others '
                   "usually means the foot moved in the straps at that pose.</p>")
    else:
        out.append('<p class="note">The model file has no per-sample residuals (made by an older version?).</p>')
    return "\n".join(out)


def _acquisition_section(session) -> str:
    out = ['<h2 id="acquisition">Acquisition</h2>']
    meta = session.header.fields
    rows = [["samples", str(session.n)],
            ["outer gimbal ψ range", f"{session.psi_deg.min():.1f}° to {session.psi_deg.max():.1f}°"],
            ["inner gimbal θ range", f"{session.theta_deg.min():.1f}° to {session.theta_deg.max():.1f}°"],
            ["platform yaw φ range", f"{session.phi_deg.min():.1f}° to {session.phi_deg.max():.1f}°"],
            ["heel positions", "yes" if session.has_positions else "no (directions only)"]]
    for k in ("rig_id", "pattern", "backend"):
        if k in meta:
            rows.append([esc(k), esc(meta[k])])
    out.append(table(["", ""], rows, cls="meta"))
    return "\n".join(out)


def _plan_section(folder: SessionFolder, model, plan, summary: dict | None, protocol) -> str:
    out = ['<h2 id="plan">4. Therapy plan</h2>']
    rom = None
    if protocol is not None:
        rom = {"df": protocol.rom.df, "pf": protocol.rom.pf, "inv": protocol.rom.inv, "ev": protocol.rom.ev}
        ex_rows = []
        for e in protocol.exercises:
            ends = {"dfpf": f"DF {e.df_deg:g}° / PF {e.pf_deg:g}°", "inev": f"INV {e.inv_deg:g}° / EV {e.ev_deg:g}°",
                    "circumduction": f"DF {e.df_deg:g}°, INV {e.inv_deg:g}°, PF {e.pf_deg:g}°, EV {e.ev_deg:g}°"}[e.kind]
            ex_rows.append([esc(e.label), esc(ends), str(e.reps), f"{e.max_speed_dps:g}°/s", f"{e.hold_s:g} s",
                            f"{e.period_s:g} s" if e.period_s else "time-optimal"])
        out.append(f"<h3>Protocol (<code>{esc(FILES['protocol'])}</code>)</h3>")
        out.append(f"<p>Range of motion: dorsiflexion {rom['df']:g}°, plantarflexion {rom['pf']:g}°, inversion {rom['inv']:g}°, "
                   f"eversion {rom['ev']:g}°; rest {protocol.rest_s:g} s between exercises.</p>")
        out.append(table(["exercise", "end points", "reps", "speed cap", "hold", "pace"], ex_rows))
    if plan is None:
        out.append(not_run("the plan", FILES["plan"], "ankle-ocp plan model.json --protocol protocol.toml --out plan.csv"))
        return "\n".join(out)
    lim = (summary or {}).get("limits") or {}
    if not lim:
        lim = RigLimits().to_dict()
    s = summary or {}
    out.append(f"<h3>Plan (<code>{esc(FILES['plan'])}</code>)</h3>")
    out.append(f"<p>{len(plan)} samples at {1 / plan.dt:g} Hz, {plan.duration:.1f} s"
               + (f"; {s['ratio_to_toppra']:.3f}× the acceleration-limited lower bound" if s.get("ratio_to_toppra") else "")
               + (f"; planned in {s['plan_time_s']:.2f} s" if s.get("plan_time_s") is not None else "") + ".</p>")
    if s.get("exercises"):
        rows = []
        for e in s["exercises"]:
            pk = e.get("peak_fraction", {})
            cr = e.get("clinical_range_deg", {})
            rows.append([esc(e.get("label")), esc(e.get("mode", "")), str(e.get("reps", "")), num(e.get("duration_s"), 2, " s"),
                         esc(f"DF {cr.get('df', 0):.1f}° PF {cr.get('pf', 0):.1f}° INV {cr.get('inv', 0):.1f}° EV {cr.get('ev', 0):.1f}°"),
                         esc("/".join(f"{x:.0%}" for x in pk.get("velocity", []))),
                         esc("/".join(f"{x:.0%}" for x in pk.get("acceleration", []))),
                         esc("/".join(f"{x:.0%}" for x in pk.get("jerk", [])))])
        out.append(table(["exercise", "mode", "reps", "duration", "range reached", "peak speed ψ/θ", "peak accel. ψ/θ",
                          "peak jerk ψ/θ"], rows, numeric={2, 3}))
        out.append('<p class="note">Peaks as fractions of the rig limits (100 % = at the limit; the planner never exceeds them).</p>')
    signs = model.clinical_signs() if model is not None else None
    png = figures.plan_figure(plan.t, plan.gimbal, plan.joint, plan.segment, clinical_signs=signs, rom=rom,
                              range_deg=lim.get("range_deg"), max_velocity_dps=lim.get("max_velocity_dps"))
    out.append(img(png, "planned joint and gimbal angles over time with limits"))
    return "\n".join(out)


def _run_section(folder: SessionFolder, log, plan) -> str:
    out = ['<h2 id="run">5. Run on the rig</h2>']
    if log is None:
        out.append(not_run("the therapy has not been executed", FILES["run_log"],
                           "ankle-ocp run plan.csv --rig sim|emulator|PORT --log run_log.csv"))
        return "\n".join(out)
    meta = parse_comments(log.comments)
    if len(log) == 0:
        out.append('<div class="warn">The run log has a header but no samples: the run stopped before the first '
                   "telemetry sample.</div>")
        return "\n".join(out)
    t = log.t_s - log.t_s[0]
    e_psi = log.psi_cmd_deg - log.psi_deg
    e_th = log.theta_cmd_deg - log.theta_deg
    dur = float(t[-1])
    rate = (len(t) - 1) / dur if dur > 0 else float("nan")
    rows = [["samples logged", f"{len(t)} over {dur:.1f} s (≈ {rate:.0f} Hz)"]]
    if plan is not None:
        frac = dur / plan.duration if plan.duration > 0 else float("nan")
        rows.append(["plan covered", f"{min(frac, 1.0):.0%} of the {plan.duration:.1f} s plan"])
    for name, e in (("outer gimbal ψ", e_psi), ("inner gimbal θ", e_th)):
        rows.append([f"tracking error {name} (setpoint − measured)",
                     f"RMS {np.sqrt(np.mean(e ** 2)):.3f}°, max {np.max(np.abs(e)):.3f}°"])
    servo = log.numeric("tracking_err_deg")
    if servo is not None and np.any(np.isfinite(servo)):
        sv = servo[np.isfinite(servo)]
        rows.append(["servo error (vs the firmware's interpolated command)",
                     f"RMS {np.sqrt(np.mean(sv ** 2)):.3f}°, max {np.max(np.abs(sv)):.3f}°"])
    for k in ("rig_id", "backend", "firmware", "result", "status"):
        if k in meta:
            rows.append([esc(k), esc(meta[k])])
    out.append(table(["", ""], rows, cls="meta"))
    events = log.fault_events()
    if events:
        ev_rows = [[num(ev["start_s"] - log.t_s[0], 2, " s"), num(ev["end_s"] - log.t_s[0], 2, " s"),
                    esc(", ".join(ev["names"]) or ev["text"]), esc(ev["text"])] for ev in events]
        out.append('<p class="flag">The rig reported faults during the run (motors are stopped by the firmware on a fault):</p>')
        out.append(table(["from", "to", "fault", "as logged"], ev_rows))
    else:
        out.append('<p><span class="ok">No faults</span> were reported during the run.</p>')
    summary_lines = [c for c in log.comments if c.startswith(("run ", "tracking error", "off-axis", "faults", "stopped", "motor current", "model consistency", "after the stop"))]
    if summary_lines:
        out.append("<h3>The executor's own summary (comments in <code>run_log.csv</code>)</h3>")
        out.append("<pre>" + esc("\n".join(summary_lines)) + "</pre>")
    plan_t = plan_phi = None
    if plan is not None:
        offset = 0.0
        pt = log.numeric("plan_t_s")
        if pt is not None and np.any(np.isfinite(pt)):
            k = int(np.nonzero(np.isfinite(pt))[0][0])
            offset = float(t[k] - pt[k])  # the approach move comes before the plan's t = 0
        plan_t, plan_phi = plan.t + offset, plan.phi_deg
    cur = [log.numeric(c) for c in ("current_psi_a", "current_theta_a")]
    current = np.column_stack(cur) if all(c is not None for c in cur) else None
    limit = current_limit_a(log.comments)
    if current is not None and np.isfinite(current).any():
        pk = np.nanmax(current, axis=0)
        rows_c = f"peak ψ {pk[0]:.2f} A, θ {pk[1]:.2f} A"
        if limit is not None:
            rows_c += f" against the limits {limit[0]:.2f} / {limit[1]:.2f} A"
        out.append(f"<p>Motor current: {esc(rows_c)}.</p>")
    png = figures.run_figure(t, log.psi_cmd_deg, log.theta_cmd_deg, log.psi_deg, log.theta_deg, log.phi_deg, log.fault,
                             plan_t, plan_phi, current=current, current_limit=limit)
    out.append(img(png, "commanded versus measured gimbal angles, tracking error, platform yaw and motor current"))
    return "\n".join(out)


def _references() -> str:
    items = [f"<li>{esc(v)}</li>" for v in REFERENCES.values()]
    items.append(f"<li>{esc(PAPER_REFERENCE)} (identification method and rig)</li>")
    return '<h2 id="refs">References</h2><ol class="refs">' + "".join(items) + "</ol>"


def build_report(folder: str | SessionFolder) -> str:
    """The report of a session folder as one self-contained HTML string."""
    sf = folder if isinstance(folder, SessionFolder) else SessionFolder(folder)
    sf.check_folder()
    session = sf.load_session()
    mdict = sf.load_model_dict()
    model = sf.load_model()
    protocol = sf.load_protocol()
    plan = sf.load_plan()
    summary = sf.load_plan_summary()
    log = sf.load_run_log()
    if not any(s["present"] for s in sf.stages()):
        raise BadInput("no session files here (expected session.csv, model.json, protocol.toml, plan.csv or run_log.csv)",
                       file=str(sf.root))

    warnings: list[str] = []
    truth = None
    if session is not None:
        h = session.header
        truth = (h.sim_axes, h.side) if h.sim_axes is not None else None
        if truth is not None and model is not None and truth[1] not in (None, model.side):
            truth = None  # truth given for another side: not comparable
    if model is not None:
        for comments, what in ((session.comments if session is not None else [], FILES["session"]),
                               (log.comments if log is not None else [], FILES["run_log"])):
            meta = parse_comments(comments)
            for w in check_compatibility(model, side=meta.get("side"), rig_id=meta.get("rig_id")):
                warnings.append(f"{what}: {w}")

    for source, what in ((session, FILES["session"]), (log, FILES["run_log"])):
        warnings.extend(f"{what}: {w}" for w in (source.warnings if source is not None else []))
    parts = [_header(sf, mdict, session, warnings)]
    if session is not None:
        parts.append(_acquisition_section(session))
    if model is None:
        how = "ankle-ocp identify session.csv --out model.json"
        parts.append('<h2 id="axes">1. Identified axes</h2>' + not_run("identification", FILES["model"], how))
        parts.append('<h2 id="clinical">2. The axes in clinical terms</h2>' + not_run("identification", FILES["model"], how))
        parts.append('<h2 id="fit">3. Fit quality and identifiability</h2>' + not_run("identification", FILES["model"], how))
    else:
        axes_html, truth_axes = _axes_section(sf, model, mdict or {}, truth)
        parts.append(axes_html)
        parts.append(_clinical_section(model, truth_axes))
        parts.append(_fit_section(sf, model, mdict or {}, session))
    parts.append(_plan_section(sf, model, plan, summary, protocol))
    parts.append(_run_section(sf, log, plan))
    parts.append(_references())
    title = f"ankle-ocp report: {(mdict or {}).get('patient_id', 'session')}"
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body><main>\n"
            + "\n".join(parts) + "\n</main></body></html>\n")
