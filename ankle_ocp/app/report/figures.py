"""The report's pictures (matplotlib, Agg): each function returns PNG bytes.

Geometry is drawn in the model's anatomical frame (X anterior, Y up, Z lateral for a right foot,
origin at the heel point P), mirrored back to the real side for a left foot so the picture looks
like the patient's foot. Anatomical views are orthographic projections of the 3-D scene:

* sagittal, seen from the lateral side (anterior to the right for a right foot),
* frontal, seen from the front (the patient's medial side to the viewer's right for a right foot),
* transverse, seen from above with the toes up,

plus one oblique 3-D view. The 95 % confidence cones are usually a fraction of a degree; when they
would be invisible they are drawn enlarged by a stated factor (the true half-angles are printed).
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np

AXIS_COLORS = {"ttj": "#c0392b", "stj": "#1f5fa8"}
AXIS_NAMES = {"ttj": "TTJ (tibiotalar)", "stj": "STJ (subtalar)"}
OUTLINE = "#8a8f98"
DPI = 100


STYLE = {"font.size": 10, "axes.titlesize": 11, "legend.fontsize": 8.5, "axes.spines.top": False,
         "axes.spines.right": False}


def _plt():
    import matplotlib  # local import: matplotlib is heavy, loaded only to draw
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local import: matplotlib is heavy, loaded only to draw
    plt.rcParams.update(STYLE)
    return plt


def figure(**kw):
    """A matplotlib Figure in the report's style without pyplot (its import and figure manager are
    more than a page that saves one picture needs): ``fig.subplots``, then ``fig.savefig``."""
    import matplotlib  # local import: matplotlib is heavy, loaded only to draw
    from matplotlib.figure import Figure  # local import: matplotlib is heavy, loaded only to draw
    matplotlib.rcParams.update(STYLE)
    return Figure(**kw)


def pyplot():
    """matplotlib.pyplot on the Agg back-end, with the report's style (loaded on first use)."""
    return _plt()


def png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    _plt().close(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# Foot / shank outline (right foot, anatomical frame, mm, heel point P at the origin, sole y = 0)
# --------------------------------------------------------------------------------------------
def _closed(pts) -> np.ndarray:
    a = np.asarray(pts, float)
    return np.vstack([a, a[:1]])


ALL_VIEWS = frozenset({"Sagittal", "Frontal", "Transverse", "Oblique"})


def foot_outline() -> list[tuple[np.ndarray, frozenset]]:
    """Polylines (n×3, X,Y,Z) of a simple right foot and shank, each with the views it is drawn in
    (a section seen edge-on is left out of that view)."""
    sole_xz = [(-45, 0), (-40, -20), (-20, -27), (40, -24), (110, -36), (165, -42), (200, -30), (214, -10),
               (210, 10), (195, 28), (168, 44), (120, 42), (40, 33), (-20, 29), (-40, 20)]
    sole = _closed([(x, 0.0, z) for x, z in sole_xz])
    profile_xy = [(-45, 0), (-52, 25), (-45, 55), (-32, 100), (-30, 240), (30, 240), (33, 100), (45, 72),
                  (100, 52), (165, 28), (205, 16), (214, 5), (214, 0)]
    profile = np.array([(x, y, 0.0) for x, y in profile_xy], float)
    lines = [(sole, ALL_VIEWS), (profile, frozenset({"Sagittal", "Oblique"}))]
    th = np.linspace(0, 2 * np.pi, 49)
    for y in (100.0, 240.0):
        lines.append((np.column_stack([32 * np.cos(th), np.full_like(th, y), 30 * np.sin(th)]),
                      frozenset({"Frontal", "Transverse", "Oblique"})))
    for z in (-30.0, 30.0):  # medial/lateral generators of the shank
        lines.append((np.array([(0, 100, z), (0, 240, z)], float), frozenset({"Frontal", "Oblique"})))
    sections = frozenset({"Frontal", "Oblique"})
    # midfoot cross-section (x = 70): sole to dorsum
    cs = [(-26, 0), (-30, 20), (-18, 45), (0, 50), (20, 42), (36, 15), (36, 0)]
    lines.append((np.array([(70.0, y, z) for z, y in cs], float), sections))
    # heel cross-section (x = -20)
    hs = [(-27, 0), (-30, 30), (-22, 60), (0, 68), (22, 58), (29, 30), (29, 0)]
    lines.append((np.array([(-20.0, y, z) for z, y in hs], float), sections))
    return lines


MALLEOLI = {"medial malleolus": np.array([5.0, 85.0, -30.0]), "lateral malleolus": np.array([-10.0, 68.0, 32.0])}


# --------------------------------------------------------------------------------------------
# Views
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class View:
    name: str
    subtitle: str
    right: np.ndarray  #: screen x direction in the (real-side) anatomical frame
    up: np.ndarray     #: screen y direction
    labels: tuple[str, str, str, str]  #: left, right, bottom, top edge words

    def project(self, pts: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(pts)
        return np.column_stack([pts @ self.right, pts @ self.up])


def views(side: str) -> list[View]:
    """Sagittal (from lateral), frontal (from the front), transverse (from above) for ``side``.

    Coordinates are the real-side frame: Z is lateral for a right foot, medial for a left foot.
    """
    X, Y, Z = np.eye(3)
    lat = Z if side == "right" else -Z          # lateral direction in the real-side frame
    # camera on the lateral side looking medially, Y up: screen right = d × up with d = −lat
    sag_right = np.cross(-lat, Y)
    sag_labels = ("posterior", "anterior", "", "superior") if sag_right @ X > 0 else ("anterior", "posterior", "", "superior")
    front_right = np.cross(-X, Y)              # camera in front looking back
    fr = ("lateral", "medial") if front_right @ lat < 0 else ("medial", "lateral")
    top_right = np.cross(-Y, X)                # camera above, toes up on the page
    tr = ("lateral", "medial") if top_right @ lat < 0 else ("medial", "lateral")
    return [
        View("Sagittal", "seen from the lateral side", sag_right, Y, sag_labels),
        View("Frontal", "seen from the front", front_right, Y, (fr[0], fr[1], "", "superior")),
        View("Transverse", "seen from above", top_right, X, (tr[0], tr[1], "posterior", "anterior")),
    ]


def _to_side(pts: np.ndarray, side: str) -> np.ndarray:
    pts = np.array(pts, float)
    if side == "left":
        pts = pts * np.array([1.0, 1.0, -1.0])
    return pts


def cone_points(apex: np.ndarray, u: np.ndarray, half_angle_deg: float, length: float, n: int = 72) -> np.ndarray:
    """Base circle of the cone of half-angle ``half_angle_deg`` about ``u`` at distance ``length``."""
    u = u / np.linalg.norm(u)
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    r = length * math.tan(math.radians(half_angle_deg))
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return apex + length * u + r * (np.outer(np.cos(th), e1) + np.outer(np.sin(th), e2))


def cone_directions(u: np.ndarray, half_angle_deg: float, n: int = 72) -> np.ndarray:
    """Unit directions on the boundary of the cone (for ranges of derived angles)."""
    d = cone_points(np.zeros(3), u, half_angle_deg, 1.0, n)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def exaggeration(ci95: list[float | None], min_visible_deg: float = 4.0, max_drawn_deg: float = 25.0) -> int:
    """Integer factor so the cones are visible (1 when they already are)."""
    vals = [c for c in ci95 if c is not None and math.isfinite(c) and c > 0]
    if not vals or max(vals) >= min_visible_deg:
        return 1
    for k in (2, 5, 10, 20, 50, 100):
        if max(vals) * k >= min_visible_deg or max(vals) * k * 2 > max_drawn_deg:
            return k
    return 100


def _hull(pts2: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull  # local import: scipy.spatial takes ~0.13 s to load, for the report only
    try:
        h = ConvexHull(pts2)
        return pts2[h.vertices]
    except Exception:  # degenerate (cone seen exactly end-on with zero width)
        return pts2


@dataclass
class AxisDrawing:
    key: str                 #: "ttj" | "stj"
    point: np.ndarray        #: a point on the axis (anatomical right-foot frame, mm)
    direction: np.ndarray    #: unit direction (anatomical right-foot frame)
    ci95_deg: float | None
    typical: np.ndarray | None = None  #: literature mean direction
    truth: np.ndarray | None = None    #: simulated truth, if known


def axes_figure(axes: list[AxisDrawing], side: str, heel: np.ndarray, title: str = "") -> tuple[bytes, int]:
    """Three orthographic anatomical views + an oblique 3-D view. Returns (PNG, cone factor)."""
    plt = _plt()
    k = exaggeration([a.ci95_deg for a in axes])
    L = 75.0          # half-length of each axis line, mm
    Lc = 65.0         # cone length, mm
    outline = [(_to_side(p + heel, side), vs) for p, vs in foot_outline()]
    mall = {n: _to_side(p + heel, side) for n, p in MALLEOLI.items()}
    scene = []
    for a in axes:
        p = _to_side(a.point, side)
        u = _to_side(a.direction, side)
        scene.append((a, p, u / np.linalg.norm(u)))

    fig = plt.figure(figsize=(13, 11.5))
    gs = fig.add_gridspec(2, 2, hspace=0.12, wspace=0.06, left=0.03, right=0.97, top=0.92, bottom=0.07)
    for i, v in enumerate(views(side)):
        ax = fig.add_subplot(gs[i // 2, i % 2])
        for line, vs in outline:
            if v.name not in vs:
                continue
            q = v.project(line)
            ax.plot(q[:, 0], q[:, 1], color=OUTLINE, lw=1.1, zorder=1)
        for n, m in mall.items():
            q = v.project(m)[0]
            ax.plot(*q, "o", ms=5, mfc="white", mec=OUTLINE, zorder=2)
        for a, p, u in scene:
            col = AXIS_COLORS[a.key]
            if a.ci95_deg:
                for sgn in (1, -1):
                    base = cone_points(p, sgn * u, min(a.ci95_deg * k, 40.0), Lc)
                    poly = _hull(v.project(np.vstack([p, base])))
                    ax.fill(poly[:, 0], poly[:, 1], color=col, alpha=0.22, lw=0, zorder=3)
                    ax.plot(*_closed(poly).T, color=col, lw=0.6, alpha=0.6, zorder=3)
            if a.typical is not None:
                ut = _to_side(a.typical, side)
                q = v.project(np.array([p - L * ut, p + L * ut]))
                ax.plot(q[:, 0], q[:, 1], color=col, lw=1.0, ls=(0, (4, 3)), alpha=0.55, zorder=4)
            if a.truth is not None:
                ut = _to_side(a.truth, side)
                q = v.project(np.array([p - L * ut, p + L * ut]))
                ax.plot(q[:, 0], q[:, 1], color="black", lw=0.9, ls=":", zorder=6)
            q = v.project(np.array([p - L * u, p + L * u]))
            ax.plot(q[:, 0], q[:, 1], color=col, lw=2.2, zorder=5)
            ax.plot(*v.project(p)[0], "o", color=col, ms=4, zorder=6)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        for s in ax.spines.values():
            s.set_visible(False)
        # frame the foot with margins for the edge words
        allq = np.vstack([v.project(l) for l, _ in outline] + [v.project(np.array([p - L * u, p + L * u])) for _, p, u in scene])
        lo, hi = allq.min(axis=0), allq.max(axis=0)
        pad = 28
        ax.set_xlim(lo[0] - pad - 15, hi[0] + pad + 15)
        ax.set_ylim(lo[1] - pad - 10, hi[1] + pad)
        xl, xr = ax.get_xlim()
        yb, yt = ax.get_ylim()
        style = dict(color="#555", fontsize=9, style="italic")
        ax.text(xl, (yb + yt) / 2, v.labels[0], ha="left", va="center", rotation=90, **style)
        ax.text(xr, (yb + yt) / 2, v.labels[1], ha="right", va="center", rotation=90, **style)
        ax.text((xl + xr) / 2, yt, v.labels[3], ha="center", va="top", **style)
        # 50 mm scale bar, top-left inside the frame (empty in all three views)
        x0, y0 = xl + 22, yt - 30
        ax.plot([x0, x0 + 50], [y0, y0], color="#333", lw=2)
        ax.text(x0 + 25, y0 + 4, "50 mm", ha="center", va="bottom", fontsize=8, color="#333")
        ax.set_title(f"{v.name} view ({v.subtitle})", loc="left")

    ax3 = fig.add_subplot(gs[1, 1], projection="3d")
    _oblique(ax3, outline, scene, side, k, L, Lc)
    handles = [plt.Line2D([], [], color=AXIS_COLORS[a.key], lw=2.2, label=f"{AXIS_NAMES[a.key]} identified")
               for a, _, _ in scene]
    handles += [plt.matplotlib.patches.Patch(color="#777", alpha=0.3,
                                             label="95 % confidence cone" + (f" (drawn ×{k})" if k > 1 else ""))]
    if any(a.typical is not None for a in axes):
        handles.append(plt.Line2D([], [], color="#777", lw=1.0, ls=(0, (4, 3)), label="typical axis (literature mean)"))
    if any(a.truth is not None for a in axes):
        handles.append(plt.Line2D([], [], color="black", lw=0.9, ls=":", label="simulated truth"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    cones = ", ".join(f"{a.key.upper()} {a.ci95_deg:.2f}°" for a in axes if a.ci95_deg)
    sub = f"95 % cones drawn ×{k} to be visible; true half-angles {cones}" if k > 1 else f"95 % cone half-angles {cones}"
    fig.suptitle((title + "\n" if title else "") + sub, fontsize=11)
    return png_bytes(fig), k


def _oblique(ax, outline, scene, side, k, L, Lc) -> None:
    # matplotlib 3-D: x = anterior, y = −Z(real side), z = up keeps the picture right-handed
    def m(p):
        p = np.atleast_2d(p)
        return p[:, 0], -p[:, 2], p[:, 1]

    for line, vs in outline:
        if "Oblique" in vs:
            ax.plot(*m(line), color=OUTLINE, lw=0.9)
    for a, p, u in scene:
        col = AXIS_COLORS[a.key]
        if a.ci95_deg:
            ang = math.radians(min(a.ci95_deg * k, 40.0))
            for sgn in (1, -1):
                w = sgn * u
                e1 = np.cross(w, [0.0, 0.0, 1.0] if abs(w[2]) < 0.9 else [1.0, 0.0, 0.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(w, e1)
                s = np.linspace(0, Lc, 8)[:, None]
                th = np.linspace(0, 2 * np.pi, 40)[None, :]
                r = s * math.tan(ang)
                P = [p[i] + s * w[i] + r * (np.cos(th) * e1[i] + np.sin(th) * e2[i]) for i in range(3)]
                ax.plot_surface(P[0], -P[2], P[1], color=col, alpha=0.18, linewidth=0, shade=False)
        q = np.array([p - L * u, p + L * u])
        ax.plot(*m(q), color=col, lw=2.2)
    ax.set_proj_type("ortho")
    ax.view_init(elev=18, azim=-58 if side == "right" else -122)
    ax.set_xlim(-60, 220)
    ax.set_ylim(-140, 140)
    ax.set_zlim(-15, 265)
    ax.set_box_aspect((1, 1, 1), zoom=1.3)
    ax.set_axis_off()
    ax.set_title("Oblique 3-D view", loc="left", y=0.98)


# --------------------------------------------------------------------------------------------
# Clinical angles against normal ranges
# --------------------------------------------------------------------------------------------
def clinical_figure(rows: list[dict]) -> bytes:
    """One strip per clinical angle: literature range, mean ± sd, the patient's value with its range."""
    plt = _plt()
    n = len(rows)
    fig, axs = plt.subplots(n, 1, figsize=(11, 1.25 * n + 0.8))
    axs = np.atleast_1d(axs)
    for ax, r in zip(axs, rows):
        lo, hi, mu, sd = r["low_deg"], r["high_deg"], r["mean_deg"], r["sd_deg"]
        vals = [lo, hi, r["value_deg"], r.get("cone_low_deg", r["value_deg"]), r.get("cone_high_deg", r["value_deg"])]
        if r.get("truth_deg") is not None:
            vals.append(r["truth_deg"])
        span = max(vals) - min(vals)
        xmin, xmax = min(vals) - 0.12 * span - 2, max(vals) + 0.12 * span + 2
        ax.axvspan(lo, hi, color="#d6ecd9", zorder=0)
        ax.axvspan(mu - sd, mu + sd, color="#9fd3a8", zorder=1)
        ax.axvline(mu, color="#2e7d32", lw=1, zorder=2)
        col = "#c0392b" if r["flag"] else "#1f2d3d"
        el, eh = r["value_deg"] - r.get("cone_low_deg", r["value_deg"]), r.get("cone_high_deg", r["value_deg"]) - r["value_deg"]
        ax.errorbar([r["value_deg"]], [0], xerr=[[max(el, 0)], [max(eh, 0)]], fmt="o", color=col, ms=8, capsize=5, zorder=5)
        if r.get("truth_deg") is not None:
            ax.plot([r["truth_deg"]], [0], marker="x", color="black", ms=8, mew=1.5, zorder=6, ls="none")
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(-1, 1)
        ax.set_yticks([])
        ax.spines["left"].set_visible(False)
        ax.set_title(f"{r['name']}: {r['value_deg']:.1f}°  (normal {mu:g} ± {sd:g}°, observed {lo:g} to {hi:g}°) [{r['ref_no']}]",
                     loc="left", fontsize=10, color=col)
        ax.tick_params(axis="x", labelsize=8.5)
    axs[-1].set_xlabel("degrees")
    from matplotlib.patches import Patch  # local import: matplotlib is heavy, loaded only to draw
    handles = [Patch(color="#d6ecd9", label="range observed in the literature"),
               Patch(color="#9fd3a8", label="mean ± 1 sd"),
               plt.Line2D([], [], marker="o", color="#1f2d3d", ls="none", label="this patient (bar: over the 95 % cone)")]
    if any(r.get("truth_deg") is not None for r in rows):
        handles.append(plt.Line2D([], [], marker="x", color="black", ls="none", label="simulated truth"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1), h_pad=1.2)
    return png_bytes(fig)


# --------------------------------------------------------------------------------------------
# Fit quality
# --------------------------------------------------------------------------------------------
def fit_figure(residual_deg: np.ndarray, psi: np.ndarray | None, theta: np.ndarray | None,
               rms_deg: float | None) -> bytes:
    plt = _plt()
    has_pattern = psi is not None and theta is not None and len(psi) == len(residual_deg)
    fig, axs = plt.subplots(1, 2 if has_pattern else 1, figsize=(12, 4.2), squeeze=False)
    ax = axs[0, 0]
    idx = np.arange(1, len(residual_deg) + 1)
    ax.bar(idx, residual_deg, color="#5b8bd0", width=0.75)
    if rms_deg is not None:
        ax.axhline(rms_deg, color="#c0392b", lw=1, ls="--", label=f"RMS {rms_deg:.3f}°")
        ax.legend(loc="upper right")
    ax.set_xlabel("sample")
    ax.set_ylabel("orientation misfit, °")
    ax.set_title("Per-sample residual (measured vs model platform orientation)", loc="left")
    if len(idx) <= 40:
        ax.set_xticks(idx)
        ax.tick_params(axis="x", labelsize=8 if len(idx) <= 25 else 6)
    ax.grid(axis="y", alpha=0.3)
    if has_pattern:
        ax = axs[0, 1]
        ax.plot(psi, theta, color="#bbb", lw=0.8, zorder=1)
        sc = ax.scatter(psi, theta, c=residual_deg, cmap="viridis", s=60, zorder=2, edgecolors="k", linewidths=0.4)
        if len(psi) <= 40:
            for i, (x, y) in enumerate(zip(psi, theta), start=1):
                ax.annotate(str(i), (x, y), xytext=(5, 4), textcoords="offset points", fontsize=7.5)
        cb = fig.colorbar(sc, ax=ax, pad=0.02)
        cb.set_label("misfit, °")
        ax.set_xlabel("outer gimbal ψ, °")
        ax.set_ylabel("inner gimbal θ, °")
        ax.set_title("Measured poses (session.csv), coloured by misfit", loc="left")
        ax.grid(alpha=0.3)
        ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    return png_bytes(fig)


# --------------------------------------------------------------------------------------------
# Plan
# --------------------------------------------------------------------------------------------
def _segments(labels: list[str]) -> list[tuple[int, int, str]]:
    out = []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            out.append((start, i - 1, labels[start]))
            start = i
    return out


def _exercise_name(label: str) -> str:
    return label.split(":")[0].split("/")[0]


def plan_figure(t: np.ndarray, gimbal: np.ndarray, joint: np.ndarray, segment: list[str], *,
                clinical_signs: tuple[float, float] | None, rom: dict | None,
                range_deg: list | None, max_velocity_dps: list | None) -> bytes:
    plt = _plt()
    fig, axs = plt.subplots(3, 1, figsize=(12, 9.2), sharex=True)
    # shade exercises
    groups: list[tuple[float, float, str]] = []
    for a, b, lab in _segments([_exercise_name(s) for s in segment]):
        if lab != "rest":
            groups.append((t[a], t[b], lab))
    for ax in axs:
        for i, (a, b, lab) in enumerate(groups):
            ax.axvspan(a, b, color="#f3f0e6" if i % 2 == 0 else "#e9eef5", zorder=0)
    for a, b, lab in groups:
        axs[0].text((a + b) / 2, 0.98, lab, transform=axs[0].get_xaxis_transform(), ha="center", va="top", fontsize=8.5,
                    color="#555")

    ax = axs[0]
    if clinical_signs is not None:
        s_df, s_inv = clinical_signs
        ax.plot(t, s_df * joint[:, 0], color="C0", label="dorsiflexion (+) / plantarflexion (−), TTJ")
        ax.plot(t, s_inv * joint[:, 1], color="C1", label="inversion (+) / eversion (−), STJ")
        ax.set_ylabel("joint angle, °")
    else:
        ax.plot(t, joint[:, 0], color="C0", label="α (TTJ)")
        ax.plot(t, joint[:, 1], color="C1", label="β (STJ)")
        ax.set_ylabel("joint angle, ° (sign as in the model)")
    if rom:
        for key, sgn, c in (("df", 1, "C0"), ("pf", -1, "C0"), ("inv", 1, "C1"), ("ev", -1, "C1")):
            if key in rom:
                ax.axhline(sgn * rom[key], color=c, ls=":", lw=1)
                ax.text(t[-1], sgn * rom[key], f" ROM {key} {rom[key]:g}°", color=c, fontsize=7.5, va="center", ha="left",
                        clip_on=False, bbox=dict(fc="white", ec="none", pad=0.5))
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=8, ncol=2, frameon=False, borderaxespad=0.2)
    ax.grid(alpha=0.3)

    ax = axs[1]
    for i, (name, c) in enumerate((("ψ outer gimbal", "C2"), ("θ inner gimbal", "C3"))):
        ax.plot(t, gimbal[:, i], color=c, label=name)
        if range_deg:
            lo, hi = range_deg[i]
            for v in (lo, hi):
                ax.axhline(v, color=c, ls="--", lw=0.8)
    ax.plot(t, gimbal[:, 2], color="C4", lw=0.9, label="φ platform yaw (passive)")
    ax.set_ylabel("gimbal angle, °")
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=8, ncol=3, frameon=False, borderaxespad=0.2)
    ax.grid(alpha=0.3)

    ax = axs[2]
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.01
    v = np.gradient(gimbal[:, :2], dt, axis=0)
    for i, (name, c) in enumerate((("dψ/dt", "C2"), ("dθ/dt", "C3"))):
        ax.plot(t, v[:, i], color=c, label=name)
        if max_velocity_dps:
            for s in (1, -1):
                ax.axhline(s * max_velocity_dps[i], color=c, ls="--", lw=0.8)
    ax.set_ylabel("gimbal speed, °/s")
    ax.set_xlabel("time, s")
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=8, ncol=2, frameon=False, borderaxespad=0.2)
    ax.grid(alpha=0.3)
    fig.suptitle("dashed: rig limits; dotted: the patient's range of motion (protocol)", fontsize=9.5, y=0.995)
    fig.tight_layout(rect=(0, 0, 0.95, 0.985))
    return png_bytes(fig)


# --------------------------------------------------------------------------------------------
# Run
# --------------------------------------------------------------------------------------------
def run_figure(t: np.ndarray, psi_cmd: np.ndarray, theta_cmd: np.ndarray, psi: np.ndarray, theta: np.ndarray,
               phi: np.ndarray, fault: np.ndarray, plan_t: np.ndarray | None = None,
               plan_phi: np.ndarray | None = None, current: np.ndarray | None = None,
               current_limit: tuple[float, float] | None = None) -> bytes:
    """Commanded and measured gimbal angles, tracking error, platform yaw, and with ``current``
    ((n, 2) A, ψ and θ motors) each motor's current against this session's limit."""
    plt = _plt()
    with_current = current is not None and np.isfinite(current).any()
    rows, heights = (4, [2.2, 1.4, 1.2, 1.2]) if with_current else (3, [2.2, 1.4, 1.2])
    fig, axs = plt.subplots(rows, 1, figsize=(12, 8.6 + (2.2 if with_current else 0.0)), sharex=True,
                            gridspec_kw={"height_ratios": heights})
    spans = []
    if len(t):
        f = fault != 0
        k = 0
        while k < len(f):
            if f[k]:
                j = k
                while j + 1 < len(f) and f[j + 1]:
                    j += 1
                spans.append((t[k], t[j] if j > k else t[k] + 0.05))
                k = j + 1
            else:
                k += 1
    for ax in axs:
        for a, b in spans:
            ax.axvspan(a, b, color="#f5b7b1", alpha=0.6, zorder=0)
    ax = axs[0]
    ax.plot(t, psi_cmd, color="C2", lw=1.6, alpha=0.55, label="ψ commanded")
    ax.plot(t, psi, color="C2", lw=0.9, ls="--", label="ψ measured")
    ax.plot(t, theta_cmd, color="C3", lw=1.6, alpha=0.55, label="θ commanded")
    ax.plot(t, theta, color="C3", lw=0.9, ls="--", label="θ measured")
    ax.set_ylabel("gimbal angle, °")
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=4, fontsize=8, frameon=False, borderaxespad=0.2)
    ax.grid(alpha=0.3)
    ax = axs[1]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    win = max(1, int(round(1.0 / dt))) if dt > 0 else 1
    for name, c, e in (("ψ", "C2", psi_cmd - psi), ("θ", "C3", theta_cmd - theta)):
        short = len(e) < win
        ax.plot(t, e, color=c, lw=1.0 if short else 0.4, alpha=1.0 if short else 0.3,
                label=f"{name}: commanded − measured" if short else None)
        if not short:  # 1 s moving RMS: readable also over a long run with encoder steps
            rms = np.sqrt(np.convolve(e ** 2, np.ones(win) / win, mode="same"))
            ax.plot(t, rms, color=c, lw=1.8, label=f"{name}: 1 s moving RMS of commanded − measured (faint: raw)")
    ax.axhline(0, color="#444", lw=0.6)
    ax.set_ylabel("tracking error, °")
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=4, fontsize=8, frameon=False, borderaxespad=0.2)
    ax.grid(alpha=0.3)
    ax = axs[2]
    ax.plot(t, phi, color="C4", lw=1.0, label="φ measured (passive)", zorder=2)
    if plan_t is not None and plan_phi is not None:
        ax.plot(plan_t, plan_phi, color="#e0a030", lw=4.0, alpha=0.45, label="φ predicted by the plan", zorder=1)
    ax.set_ylabel("platform yaw φ, °")
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=4, fontsize=8, frameon=False, borderaxespad=0.2)
    ax.grid(alpha=0.3)
    if with_current:
        ax = axs[3]
        for i, (name, c) in enumerate((("ψ", "C2"), ("θ", "C3"))):
            ax.plot(t, current[:, i], color=c, lw=0.9, label=f"{name} motor current")
            if current_limit is not None:
                ax.axhline(current_limit[i], color=c, lw=1.2, ls=":",
                           label=f"{name} current limit {current_limit[i]:.2f} A (the firmware backs off above it)")
        ax.set_ylabel("motor current, A")
        ax.set_ylim(bottom=0.0)
        ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=4, fontsize=8, frameon=False, borderaxespad=0.2)
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("time from the start of the run, s")
    if spans:
        fig.suptitle("red bands: rig reported a fault", fontsize=9.5, color="#c0392b", y=0.995)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    return png_bytes(fig)
