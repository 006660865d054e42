"""The human summary printed by ``identify``: angles with confidence, fit, anatomy."""
from __future__ import annotations

from ankle_ocp.anatomy import clinical_angles
from identification.fit import Identification


def summary(res: Identification, source: str = "") -> str:
    m = res.model
    joint = bool(res.model.extra.get("fit", {}).get("acquisitions"))
    lines = [f"Identified from {res.n_samples} samples of {source} ({res.estimator} estimator, {res.solver_status}, "
             f"{res.solve_time_s * 1e3:.0f} ms {'for the joint fit' if joint else 'in Ipopt'})"]
    lines.append(f"  TTJ  theta_z = {m.theta_z_deg:7.2f} deg  theta_y = {m.theta_y_deg:7.2f} deg   "
                 f"axis within {res.ci95_deg['ttj']:.2f} deg (95%), sd {res.sd_deg['ttj']:.2f} deg")
    lines.append(f"  STJ  phi_z   = {m.phi_z_deg:7.2f} deg  phi_y   = {m.phi_y_deg:7.2f} deg   "
                 f"axis within {res.ci95_deg['stj']:.2f} deg (95%), sd {res.sd_deg['stj']:.2f} deg")
    fit = m.extra["fit"]
    if getattr(res, "status_note", None):
        lines.append(f"  solver: {res.status_note}")
    lines.append(f"  residual RMS {res.rms_rotation_deg:.3f} deg per sample; chi2/dof = {fit['residual_variance_ratio']:.2f} "
                 f"(1 means the encoders explain the misfit; the sd is scaled by sqrt(chi2/dof) above 1, never below)")
    acq = fit.get("acquisition") or {}
    if acq.get("mode") == "continuous":
        sd = acq.get("lag_sd_s")
        lag = f"{1e3 * acq['lag_s']:.1f}" + (f" +/- {1e3 * sd:.1f}" if sd is not None else "") + " ms"
        how = "estimated" if acq.get("lag_estimated") else "given"
        lines.append(f"  continuous acquisition: platform encoder lag {lag} ({how}, positive = platform late), "
                     f"compensated; {acq['rows_used']} of {acq['rows_recorded']} rows used"
                     + (f" ({acq['rest_rows_excluded']} where a gimbal waited in its count left out)"
                        if acq.get("rest_rows_excluded") else ""))
        ind = acq.get("independent_rows_sd_deg") or {}
        rest = acq.get("rest_offset_counts")
        lines.append("  " + (f"gimbal rest offsets {rest[0]:.2f}, {rest[1]:.2f} counts; " if rest else "")
                     + f"uncertainty: {acq.get('uncertainty', '?')}"
                     + (f" (independent rows would say TTJ {ind['ttj']:.2f}, STJ {ind['stj']:.2f} deg)" if ind else ""))
        if acq.get("caution"):
            lines.append(f"  caution: {acq['caution']}")
    for a in fit.get("acquisitions") or []:       # a joint fit of several records (identification.combined)
        lag = (f", platform lag {1e3 * a['lag_s']:.1f}" + (f" +/- {1e3 * a['lag_sd_s']:.1f}" if a.get("lag_sd_s") else "")
               + " ms (estimated)") if a.get("lag_estimated") else ""
        lines.append(f"  {a['mode']} {a['source']}: {a['rows_used']} of {a['rows_recorded']} rows"
                     + (" (its distinct readings)" if a["mode"] == "continuous" and a["rows_used"] < a["rows_recorded"]
                        else "") + f", gimbal rest offsets {a['rest_offset_counts'][0]:.2f}, "
                     f"{a['rest_offset_counts'][1]:.2f} counts{lag}")
    ref = m.extra.get("refinement")
    if ref:
        lines.append(f"  refinement of {ref.get('previous', 'the previous model')}: {ref['verdict'].upper()} ("
                     + "; ".join(f"{k.upper()} moved {v['moved_deg']:.3f} deg, within {v['allowed_deg']:.3f}"
                                 f"{'' if v['within'] else ' NOT'}; cone {v['previous_cone_deg']:.3f} -> {v['cone_deg']:.3f}"
                                 for k, v in ref["axes"].items()) + ")")
    rest = (fit.get("weights") or {}).get("rest") or {}
    pr = rest.get("prior_coast_counts")
    if rest.get("estimated") and isinstance(pr, dict):
        coast = rest["coast_counts"] if rest.get("acquisitions", 1) > 1 else [rest["coast_counts"]]
        lines.append("  gimbal rest: coast (psi, theta) " + "; ".join(f"{c[0]:.2f}, {c[1]:.2f}" for c in coast)
                     + f" counts past the entry edge, estimated (prior {pr['mean'][0]:.2f} +/- {pr['sd'][0]:.2f}"
                     + ("" if pr["mean"][0] == pr["mean"][1] and pr["sd"][0] == pr["sd"][1]
                        else f", {pr['mean'][1]:.2f} +/- {pr['sd'][1]:.2f}") + ")")
    if res.rms_position_mm is not None and res.lines:
        lines.append(f"  heel residual RMS {res.rms_position_mm:.3f} mm; chain length L1+L2 = {res.lines['chain_length_mm']:.2f} mm "
                     f"(<= d = {m.positions.d_mm:g} mm)")
        lines.append(f"  TTJ line through {fmt(res.lines['ttj_line']['point_mm'])} mm, STJ line through "
                     f"{fmt(res.lines['stj_line']['point_mm'])} mm (points nearest the heel)")
    for ang in clinical_angles(m.ttj_axis(), m.stj_axis()):
        flag = ang.flag()
        lines.append(f"  {ang.name:38s} {ang.value_deg:6.1f} deg  (normal {ang.mean_deg:g} +/- {ang.sd_deg:g})"
                     + (f"  <- {flag}" if flag else ""))
    return "\n".join(lines)


def fmt(v) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"
