"""The study's outputs: one tidy table (a row per patient and arm) and a self-contained HTML summary.

The table is CSV: one row per patient × arm, one column per quantity, numbers written with
Python's shortest round-trip repr (so two runs are compared byte for byte). The summary gives per
arm the error distributions, the share of true axes inside the predicted 95 % cones, ROM excess
and therapy figures, and the ratio of each arm's RMS axis error to the reference arm's with a
paired bootstrap 95 % confidence interval over patients.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ankle_ocp import __version__
from ankle_ocp.app.report import figures
from ankle_ocp.app.report.html import CSS, esc, img, num, table

#: the table's leading columns, in this order; any other key of a row follows, sorted
COLUMNS = ("patient", "arm", "seed", "pattern", "side", "true_axes_deg", "rom_deg", "rig_seed", "backlash_deg",
           "error", "acq_s", "acq_stopped", "n_poses", "n_samples", "acq_rom_excess_deg", "ttj_err_deg",
           "stj_err_deg", "ttj_sd_deg", "stj_sd_deg", "ttj_ci95_deg", "stj_ci95_deg", "ttj_inside_cone",
           "stj_inside_cone", "chi2_dof", "identified_axes_deg", "plan_s", "plan_rom_excess_deg", "run_completed",
           "run_stop", "rms_tracking_deg", "peak_tracking_deg")
#: bootstrap resamples of the ratio's confidence interval (fixed seed: the summary is reproducible)
BOOTSTRAP = 4000


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def table_text(rows: list[dict]) -> str:
    """The tidy CSV of ``rows`` (dicts; missing values are empty cells)."""
    extra = sorted({k for r in rows for k in r} - set(COLUMNS))
    cols = [c for c in COLUMNS if any(c in r for r in rows)] + extra
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def _f(rows: list[dict], key: str) -> np.ndarray:
    return np.array([float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows], float)


def rms_ratio_ci(ref: np.ndarray, other: np.ndarray, seed: int = 0, n: int = BOOTSTRAP) -> tuple[float, float, float]:
    """RMS(ref) / RMS(other) over paired patients, with a percentile bootstrap 95 % interval."""
    ok = np.isfinite(ref) & np.isfinite(other)
    a, b = ref[ok] ** 2, other[ok] ** 2
    if len(a) < 2 or b.sum() == 0:
        return math.nan, math.nan, math.nan
    idx = np.random.default_rng(seed).integers(0, len(a), (n, len(a)))
    boot = np.sqrt(a[idx].mean(axis=1) / np.maximum(b[idx].mean(axis=1), 1e-300))
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(math.sqrt(a.mean() / b.mean())), float(lo), float(hi)


def arm_stats(rows: list[dict]) -> dict:
    good = [r for r in rows if not r.get("error")]
    out = {"n": len(rows), "failed": len(rows) - len(good)}
    for k in ("ttj", "stj"):
        e = _f(good, f"{k}_err_deg")
        out[k] = {"rms": float(np.sqrt(np.mean(e ** 2))) if len(e) else math.nan,
                  "median": float(np.median(e)) if len(e) else math.nan,
                  "p95": float(np.percentile(e, 95)) if len(e) else math.nan,
                  "sd": float(np.mean(_f(good, f"{k}_sd_deg"))) if len(e) else math.nan,
                  "inside": float(np.mean([bool(r[f"{k}_inside_cone"]) for r in good])) if good else math.nan}
    ex = _f(good, "acq_rom_excess_deg")
    out["rom_excess_max"] = float(np.max(ex)) if len(ex) else math.nan
    out["rom_breaches"] = int(np.sum(ex > 1e-6))
    out["stopped"] = sum(bool(r.get("acq_stopped")) for r in good)
    if any("plan_s" in r for r in good):
        out["plan_s"] = float(np.nanmean(_f(good, "plan_s")))
        out["plan_rom_excess_max"] = float(np.nanmax(_f(good, "plan_rom_excess_deg")))
        out["run_stops"] = sum(bool(r.get("run_stop")) for r in good)
        out["rms_tracking"] = float(np.nanmean(_f(good, "rms_tracking_deg")))
    return out


def ratios(rows: list[dict], arms: list[str], reference: str) -> dict[str, dict[str, tuple[float, float, float]]]:
    """Per arm ≠ reference: RMS error ratio reference/arm per axis, paired over patients, with its CI."""
    by = {(r["patient"], r["arm"]): r for r in rows}
    patients = sorted({r["patient"] for r in rows})

    def err(arm: str, k: str) -> np.ndarray:
        vals = []
        for p in patients:
            r = by.get((p, arm))
            vals.append(float(r[f"{k}_err_deg"]) if r and not r.get("error") else math.nan)
        return np.array(vals)

    return {a: {k: rms_ratio_ci(err(reference, k), err(a, k)) for k in ("ttj", "stj")} for a in arms if a != reference}


def _figure(rows: list[dict], arms: list[str]) -> bytes:
    plt = figures._plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, k, name in zip(axs, ("ttj", "stj"), ("TTJ", "STJ")):
        data = [_f([r for r in rows if r["arm"] == a and not r.get("error")], f"{k}_err_deg") for a in arms]
        data = [d[np.isfinite(d) & (d > 0)] for d in data]
        ax.boxplot([d if len(d) else [math.nan] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(arms) + 1), arms)
        if any(len(d) for d in data):
            ax.set_yscale("log")
        ax.set_ylabel(f"{name} axis error (deg)")
        ax.set_title(f"{name}: angle between identified and true axis")
        ax.tick_params(axis="x", labelrotation=20)
    fig.tight_layout()
    return figures.png_bytes(fig)


def summary_html(rows: list[dict], arms: list[str], reference: str, title: str, notes: list[str]) -> str:
    st = {a: arm_stats([r for r in rows if r["arm"] == a]) for a in arms}
    head = ["arm", "rows", "failed", "TTJ RMS °", "TTJ median °", "TTJ 95th pct °", "STJ RMS °", "STJ median °",
            "STJ 95th pct °", "mean sd TTJ / STJ °", "in 95 % cone TTJ / STJ", "acq. beyond ROM (rows, max °)",
            "acq. stopped"]
    body = []
    for a, s in st.items():
        t, j = s["ttj"], s["stj"]
        body.append([esc(a), str(s["n"]), str(s["failed"]), num(t["rms"], 3), num(t["median"], 3), num(t["p95"], 3),
                     num(j["rms"], 3), num(j["median"], 3), num(j["p95"], 3), f"{num(t['sd'], 3)} / {num(j['sd'], 3)}",
                     f"{num(100 * t['inside'], 0)} % / {num(100 * j['inside'], 0)} %",
                     f"{s['rom_breaches']}, {num(s['rom_excess_max'], 2)}", str(s["stopped"])])
    parts = [f"<h1>{esc(title)}</h1>", "".join(f'<p class="note">{esc(n)}</p>' for n in notes),
             "<h2>Axis errors per arm</h2>", table(head, body, numeric=set(range(1, len(head)))),
             img(_figure(rows, arms), "axis error distributions per arm")]
    rt = ratios(rows, arms, reference)
    if rt:
        rb = [[esc(a)] + [f"{num(v[0], 2)} [{num(v[1], 2)}, {num(v[2], 2)}]" for v in (d["ttj"], d["stj"])]
              for a, d in rt.items()]
        parts += [f"<h2>Improvement over {esc(reference)}</h2>",
                  f'<p class="note">RMS error of {esc(reference)} divided by that of each arm, same patients '
                  f"(paired), with a percentile bootstrap 95 % confidence interval ({BOOTSTRAP} resamples of the "
                  "patients).</p>",
                  table(["arm", "TTJ ratio [95 % CI]", "STJ ratio [95 % CI]"], rb, numeric={1, 2})]
    th = [(a, s) for a, s in st.items() if "plan_s" in s]
    if th:
        parts += ["<h2>Therapy planned from each arm's model, run on the twin of the true ankle</h2>",
                  table(["arm", "mean plan s", "planned path beyond the true ROM, max °", "runs stopped",
                         "mean RMS tracking °"],
                        [[esc(a), num(s["plan_s"], 1), num(s["plan_rom_excess_max"], 2), str(s["run_stops"]),
                          num(s["rms_tracking"], 3)] for a, s in th], numeric={1, 2, 3, 4})]
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(title)}</title><style>{CSS}</style>"
            f"</head><body><main>{''.join(parts)}<p class='note'>ankle-ocp {esc(__version__)}</p></main></body></html>")


def write_outputs(out_dir: Path, rows: list[dict], arms: list[str], reference: str, title: str, notes: list[str],
                  table_name: str = "study.csv", html_name: str = "summary.html") -> tuple[Path, Path]:
    t = out_dir / table_name
    t.write_text(table_text(rows), encoding="utf-8")
    h = out_dir / html_name
    h.write_text(summary_html(rows, arms, reference, title, notes), encoding="utf-8")
    return t, h
