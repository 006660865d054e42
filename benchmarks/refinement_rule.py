"""The refinement rule on the refits of a benchmarks/accuracy.py run: how often a genuine refit is flagged.

    .venv/bin/python benchmarks/refinement_rule.py [DIR]      (DIR: accuracy.py's --out, default /tmp/accuracy)

Every refit there is genuine (the same twin, the same foot): each patient's ``session/model.json``
(the session's model) and ``session/model_run.json`` (the run log identified with the sessions,
whose data include the session's: nested). For each axis: how far the refit moved, and the 95 %
radius of the change under three rules: C_previous - C_refined (the efficient-fit Hausman cone, the
rule before issue 31's item 2; the refit's cone when that is not positive definite), C_previous
(the previous cone alone, considered) and C_previous + C_refined (the rule now). A flag here is a
false alarm; whether the refit moved towards the truth is shown beside it. The table gives each
rule's flags over patients and axes, and the verdicts of :func:`identification.refinement.refinement`
(the relation the models' data lists give: ``shared`` where a model predates them).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp import kinematics as kin  # noqa: E402
from ankle_ocp.model import PatientModel, axis_angle_between_deg  # noqa: E402
from identification import information as info  # noqa: E402
from identification.refinement import DataRelation, data_relation, refinement  # noqa: E402


def _cov(m: PatientModel) -> np.ndarray:
    return np.radians(np.radians(np.asarray(m.extra["covariance_axes_deg2"], float)))


def _radius(axis, d: np.ndarray) -> float:
    d = 0.5 * (d + d.T)
    if not np.all(np.linalg.eigvalsh(d) > 0):
        return float("nan")
    return float(info.axis_uncertainty(tuple(kin.angles_from_axis(axis)), d).ci95_deg)


def patient_rows(folder: Path, axes, side: str) -> list[dict]:
    m0, m1 = PatientModel.load(folder / "model.json"), PatientModel.load(folder / "model_run.json")
    truth = PatientModel(*axes, side=side)
    c0, c1 = _cov(m0), _cov(m1)
    out = []
    for key, sl, u0, u1, t, cone1 in (("ttj", slice(0, 2), m0.ttj_axis_rig(), m1.ttj_axis_rig(), truth.ttj_axis(),
                                       m1.ttj_ci95_deg),
                                      ("stj", slice(2, 4), m0.stj_axis_rig(), m1.stj_axis_rig(), truth.stj_axis(),
                                       m1.stj_ci95_deg)):
        hausman = _radius(u1, c0[sl, sl] - c1[sl, sl])
        err0 = axis_angle_between_deg(getattr(m0, f"{key}_axis")(), t)
        err1 = axis_angle_between_deg(getattr(m1, f"{key}_axis")(), t)
        out.append({"axis": key, "moved": axis_angle_between_deg(u0, u1), "err0": err0, "err1": err1,
                    "hausman": hausman if np.isfinite(hausman) else cone1,
                    "previous": _radius(u0, c0[sl, sl]), "combined": _radius(u0, c0[sl, sl] + c1[sl, sl])})
    rel = data_relation(m0, m1.extra.get("data"))
    return [{**r, "verdict": refinement(m0, m1, rel).verdict.value, "relation": rel.value,
             "verdict_nested": refinement(m0, m1, DataRelation.NESTED).verdict.value} for r in out]


def main(argv=None) -> int:
    work = Path((argv or sys.argv[1:] or ["/tmp/accuracy"])[0])
    rows = []
    for f in sorted((work / "rows").glob("*.json")):
        row = json.loads(f.read_text())
        sess = work / row["key"] / "session"
        if "run" not in row or not (sess / "model_run.json").exists():
            continue
        rows.append((row["key"], patient_rows(sess, row["axes"], row["side"])))
    print(f"{len(rows)} refits of {work} (the run log with the sessions against the session's model)\n")
    print("| rule | cone of the change | axes flagged | patients flagged |")
    print("|---|---|---|---|")
    for rule, what in (("hausman", "C_previous - C_refined (before)"), ("previous", "C_previous alone (considered)"),
                       ("combined", "C_previous + C_refined (now)")):
        axes = [r["moved"] > r[rule] for _, rs in rows for r in rs]
        pats = [any(r["moved"] > r[rule] for r in rs) for _, rs in rows]
        print(f"| {rule} | {what} | {sum(axes)} of {len(axes)} | {sum(pats)} of {len(pats)} |")
    verdicts = [rs[0]["verdict_nested"] for _, rs in rows]
    print("\nverdicts now: "
          + ", ".join(f"{v} {verdicts.count(v)}" for v in sorted(set(verdicts))))
    rels = [rs[0]["relation"] for _, rs in rows]
    print("relation the models' data lists give: " + ", ".join(f"{v} {rels.count(v)}" for v in sorted(set(rels))))
    print("\n| patient | axis | moved ° | error before → after ° | C0-C1 ° | C0 ° | C0+C1 ° |")
    print("|---|---|---|---|---|---|---|")
    for key, rs in rows:
        for r in rs:
            flag = " (flagged before)" if r["moved"] > r["hausman"] else ""
            print(f"| {key} | {r['axis']} | {r['moved']:.3f}{flag} | {r['err0']:.3f} → {r['err1']:.3f} | "
                  f"{r['hausman']:.3f} | {r['previous']:.3f} | {r['combined']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
