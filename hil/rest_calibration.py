"""The rig's own servo rest: a calibrated prior of the gimbal coast, pooled from identified sessions.

Why: with the outward approach a gimbal comes to rest some *coast* past the edge of its final count
(:mod:`hil.encoders`), and every reading of that gimbal is off by the rest offset δ = (½ − coast)
count. ``identify`` estimates δ_ψ, δ_θ per session, but on patterns that hardly excite one of them
its prior decides, and the built-in prior (coast uniform over the half count past the edge: 0.25 ±
0.144 count) is a guess: the twin coasts 0.33–0.40 count, the emulator 0.05–0.51, a real rig its own.
A prior 0.1 count off biases the axes the same way in every session (benchmarks/README.md,
"design": the one-shot design's TTJ error 1.26× its bound).

The coast is a property of the rig (servo loop, gear friction, approach speed), not of the patient,
so the sessions a rig has already identified say what to expect of the next one.
:func:`pool_rest_offsets` combines their estimates, each with the prior it was identified with
taken back out, as a random-effects mean (DerSimonian–Laird): the mean coast per gimbal and the
between-session spread. The prior for a new session is that mean ± (spread ⊕ the mean's own
uncertainty). ``ankle-ocp calibrate-rest`` writes it to RIG.toml as a ``[servo_rest]`` table;
``identify --rig`` and ``design --rig`` read it back (:func:`load_rest_prior`,
:func:`with_rest_prior`).
"""
from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ankle_ocp.csvtext import read_text
from ankle_ocp.errors import BadInput
from hil.encoders import EDGE_COAST_PRIOR_COUNTS, EDGE_COAST_PRIOR_SD_COUNTS, EncoderModel

#: RIG.toml table of the calibration
TABLE = "servo_rest"
#: fewest acquisitions per gimbal a calibration is pooled from (the spread needs a few)
MIN_ACQUISITIONS = 3
#: an acquisition counts for a gimbal only if its data alone pin the coast at least this well (counts;
#: 1/√12: as well as knowing it lies somewhere in one whole count). On the twin's patient sessions
#: δ_θ is pinned to 0.04–0.06 count, δ_ψ only to 0.3–0.8 count: δ_ψ is hardly separable from the
#: axes (benchmarks/README.md), so a gimbal with too few such acquisitions keeps the built-in prior
MAX_DATA_SD_COUNTS = 1.0 / math.sqrt(12.0)
#: floor of the calibrated prior sd, counts: the twin's coast varies 0.01–0.03 count between runs
#: and with the pattern; a prior tighter than that would override what a session's data say
MIN_PRIOR_SD_COUNTS = 0.02


@dataclass(frozen=True)
class RestPrior:
    """Prior of each gimbal's coast (ψ, θ) in counts: mean and sd, and where it comes from."""

    coast_counts: tuple[float, float]
    coast_sd_counts: tuple[float, float]
    acquisitions: tuple[int, int] = (0, 0)
    source: str = "built-in"


BUILT_IN = RestPrior((EDGE_COAST_PRIOR_COUNTS,) * 2, (EDGE_COAST_PRIOR_SD_COUNTS,) * 2)


def with_rest_prior(enc: EncoderModel, prior: RestPrior | None) -> EncoderModel:
    """``enc`` with the coast prior ``prior`` (unchanged for ``None``)."""
    if prior is None:
        return enc
    return replace(enc, coast_prior_counts=tuple(prior.coast_counts),
                   coast_prior_sd_counts=tuple(prior.coast_sd_counts), coast_prior_source=prior.source)


def describe_prior(enc: EncoderModel) -> str:
    """One line on the coast prior ``enc`` carries (for summaries and pattern headers)."""
    m, sd = enc.coast_prior_counts, enc.coast_prior_sd_counts
    return (f"coast prior psi {m[0]:.3f} +- {sd[0]:.3f}, theta {m[1]:.3f} +- {sd[1]:.3f} counts, "
            f"{enc.coast_prior_source}")


# --- reading the estimates of identified sessions -------------------------------------------------

@dataclass(frozen=True)
class RestEstimate:
    """One acquisition's coast estimate per gimbal with the prior taken back out (counts)."""

    file: str
    rig_id: str | None
    coast: np.ndarray       # (2,) data-only estimate (nan where the data say less than the prior)
    sd: np.ndarray          # (2,)


def _prior_of(rest: dict, file: str) -> tuple[np.ndarray, np.ndarray]:
    p = rest.get("prior_coast_counts")
    if isinstance(p, dict):
        return np.broadcast_to(np.asarray(p["mean"], float), (2,)), np.broadcast_to(np.asarray(p["sd"], float), (2,))
    if isinstance(p, list) and len(p) == 2:      # models written before the prior was per gimbal
        return np.full(2, float(p[0])), np.full(2, float(p[1]))
    raise BadInput("the rest record has no prior_coast_counts (identified by an older ankle-ocp?)", file=file,
                   where="fit.weights.rest.prior_coast_counts")


def _data_only(post_mean: np.ndarray, post_sd: np.ndarray, prior_mean: np.ndarray, prior_sd: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Take a Gaussian prior back out of a posterior: what the session's data alone say (nan where
    the posterior is no tighter than the prior: the data said nothing)."""
    prec = 1.0 / post_sd ** 2 - 1.0 / prior_sd ** 2
    ok = prec > 1e-9 / prior_sd ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = np.where(ok, (post_mean / post_sd ** 2 - prior_mean / prior_sd ** 2) / prec, np.nan)
        sd = np.where(ok, 1.0 / np.sqrt(np.where(ok, prec, 1.0)), np.nan)
    return mean, sd


def read_rest_estimates(path: str | Path) -> list[RestEstimate]:
    """The per-acquisition coast estimates in a model JSON (``identify`` of a stop-and-go session
    acquired with the outward approach; one per acquisition of a combined session)."""
    path = Path(path)
    try:
        d = json.loads(read_text(path, "model JSON"))
    except json.JSONDecodeError as exc:
        raise BadInput(f"not a model JSON (line {exc.lineno}: {exc.msg})", file=str(path)) from None
    rest = (d.get("fit") or {}).get("weights", {}).get("rest") if isinstance(d, dict) else None
    return rest_estimates_from_record(rest, str(path), d.get("rig_id") if isinstance(d, dict) else None)


def rest_estimates_from_record(rest: Any, name: str, rig_id: str | None = None) -> list[RestEstimate]:
    """The per-acquisition estimates in one ``fit.weights.rest`` record of ``identify`` (``name``
    says where it comes from in messages)."""
    if not isinstance(rest, dict) or rest.get("model") != "edge-outward" or not rest.get("estimated"):
        raise BadInput("no estimated gimbal rest offsets in this model: calibrate-rest needs models identified "
                       "from stop-and-go sessions acquired with the outward approach (a session with "
                       "'# servo_rest: edge-outward', as acquire writes by default)", file=name,
                       where="fit.weights.rest")
    try:
        off = np.asarray(rest["offset_counts"], float).reshape(-1, 2)
        sd = np.asarray(rest["offset_sd_counts"], float).reshape(-1, 2)
    except (KeyError, ValueError, TypeError):
        raise BadInput("expected offset_counts and offset_sd_counts, two numbers per acquisition", file=name,
                       where="fit.weights.rest.offset_counts") from None
    if off.shape != sd.shape:
        raise BadInput("offset_counts and offset_sd_counts differ in length", file=name,
                       where="fit.weights.rest.offset_sd_counts")
    pm, ps = _prior_of(rest, name)
    out = []
    for a in range(len(off)):
        if not (np.all(np.isfinite(off[a])) and np.all(sd[a] > 0)):
            raise BadInput(f"acquisition {a + 1}: offsets {off[a].tolist()} ± {sd[a].tolist()} are not usable",
                           file=name, where="fit.weights.rest.offset_counts")
        coast, csd = _data_only(0.5 - off[a], sd[a], pm, ps)
        out.append(RestEstimate(name + (f" (acquisition {a + 1})" if len(off) > 1 else ""), rig_id, coast, csd))
    return out


# --- pooling ----------------------------------------------------------------------------------

def _random_effects(y: np.ndarray, sd: np.ndarray) -> tuple[float, float, float]:
    """DerSimonian–Laird: (mean, between-acquisition sd τ, sd of the mean)."""
    w = 1.0 / sd ** 2
    mu_fe = float(np.sum(w * y) / np.sum(w))
    q = float(np.sum(w * (y - mu_fe) ** 2))
    c = float(np.sum(w) - np.sum(w ** 2) / np.sum(w))
    tau2 = max(0.0, (q - (len(y) - 1)) / c) if c > 0 else 0.0
    ws = 1.0 / (sd ** 2 + tau2)
    return float(np.sum(ws * y) / np.sum(ws)), math.sqrt(tau2), float(math.sqrt(1.0 / np.sum(ws)))


def pool_rest_offsets(estimates: list[RestEstimate]) -> tuple[RestPrior, dict]:
    """The calibrated prior from per-acquisition estimates, and what went into it (for the summary)."""
    rigs = sorted({e.rig_id for e in estimates if e.rig_id not in (None, "", "unknown")})
    if len(rigs) > 1:
        raise BadInput(f"the models come from different rigs ({', '.join(rigs)}); the coast is a property of one "
                       "rig: calibrate each rig from its own sessions", where="rig_id")
    mean, sd, n, detail = [], [], [], {}
    for g, name in enumerate(("psi", "theta")):
        y = np.array([e.coast[g] for e in estimates])
        s = np.array([e.sd[g] for e in estimates])
        ok = np.isfinite(y) & np.isfinite(s) & (s <= MAX_DATA_SD_COUNTS)
        if ok.sum() < MIN_ACQUISITIONS:        # the sessions do not say: this gimbal keeps the built-in prior
            mean.append(BUILT_IN.coast_counts[g])
            sd.append(BUILT_IN.coast_sd_counts[g])
            n.append(0)
            detail[name] = {"calibrated": False, "used": int(ok.sum()), "left_out": int((~ok).sum()),
                            "data_sd_counts": s[np.isfinite(s)].tolist()}
            continue
        mu, tau, se = _random_effects(y[ok], s[ok])
        if not 0.0 <= mu <= 0.5:
            raise BadInput(f"the pooled {name} coast {mu:.3f} count is outside the half count past the entry edge "
                           "(0..0.5) the firmware can rest in: are these sessions from this rig's firmware "
                           "with the outward approach?", where=name)
        mean.append(mu)
        sd.append(max(math.hypot(tau, se), MIN_PRIOR_SD_COUNTS))
        n.append(int(ok.sum()))
        detail[name] = {"calibrated": True, "coast_counts": mu, "between_sd_counts": tau, "mean_sd_counts": se, "used": int(ok.sum()),
                        "left_out": int((~ok).sum()), "estimates": y[ok].tolist(), "sds": s[ok].tolist()}
    if max(n) == 0:
        raise BadInput(f"none of the {len(estimates)} acquisitions pins a gimbal's rest offset to better than "
                       f"{MAX_DATA_SD_COUNTS:.2f} count by its data alone, on either gimbal (at least "
                       f"{MIN_ACQUISITIONS} must): nothing to calibrate; add identified sessions with more poses "
                       "(e.g. grid:20:5)", where="models")
    src = (f"calibrate-rest from {n[0]}, {n[1]} acquisitions" + (f" on rig {rigs[0]}" if rigs else "")
           + ("; psi built in (not determined)" if n[0] == 0 else "")
           + ("; theta built in (not determined)" if n[1] == 0 else ""))
    return RestPrior((mean[0], mean[1]), (sd[0], sd[1]), (n[0], n[1]), src), detail


# --- RIG.toml -----------------------------------------------------------------------------------

def _pair(val: Any, file: str, key: str, lo: float, hi: float) -> tuple[float, float]:
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        val = [val, val]
    if (not isinstance(val, list) or len(val) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in val)):
        raise BadInput(f"expected two numbers [psi, theta], got {val!r}", file=file, where=f"{TABLE}.{key}")
    for v in val:
        if not lo <= v <= hi:
            raise BadInput(f"expected {lo:g}..{hi:g} counts, got {v:g}", file=file, where=f"{TABLE}.{key}")
    return float(val[0]), float(val[1])


def rest_prior_from_table(t: Any, file: str) -> RestPrior:
    """Validate a ``[servo_rest]`` table (``coast_counts``, ``coast_sd_counts``, optional
    ``acquisitions`` and ``source``)."""
    if not isinstance(t, dict):
        raise BadInput(f"expected a [{TABLE}] table", file=file, where=TABLE)
    known = ("coast_counts", "coast_sd_counts", "acquisitions", "source")
    for k in t:
        if k not in known:
            raise BadInput(f"unknown key (valid: {', '.join(known)})", file=file, where=f"{TABLE}.{k}")
    for k in known[:2]:
        if k not in t:
            raise BadInput("missing (written by ankle-ocp calibrate-rest)", file=file, where=f"{TABLE}.{k}")
    mean = _pair(t["coast_counts"], file, "coast_counts", 0.0, 0.5)
    sd = _pair(t["coast_sd_counts"], file, "coast_sd_counts", 1e-3, 0.5)
    acq = t.get("acquisitions", [0, 0])
    acq = tuple(int(v) for v in _pair(acq, file, "acquisitions", 0, 1e9))
    return RestPrior(mean, sd, acq, str(t.get("source", f"{file} [{TABLE}]")))


def load_rest_prior(path: str | Path | None) -> RestPrior | None:
    """The ``[servo_rest]`` calibration of RIG.toml; ``None`` if no file or no such table."""
    if path is None:
        return None
    path = Path(path)
    try:
        data = tomllib.loads(read_text(path, "rig file"))
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"not valid TOML ({exc})", file=str(path)) from None
    if TABLE not in data:
        return None
    return rest_prior_from_table(data[TABLE], path.name)


def rig_text_with(text: str, prior: RestPrior, comment: list[str]) -> str:
    """RIG.toml text with its ``[servo_rest]`` table (if any) replaced by ``prior``; every other
    line, comments included, kept as it was."""
    out, skip = [], False
    for line in text.splitlines():
        head = re.match(r"\s*\[\s*([^\]]+?)\s*\]", line)
        if head:
            skip = head.group(1) == TABLE
        if not skip:
            out.append(line)
    while out and not out[-1].strip():
        out.pop()
    src = prior.source.replace("\\", "/").replace('"', "'")
    table = [*(f"# {c}" for c in comment), f"[{TABLE}]",
             f"coast_counts = [{prior.coast_counts[0]:.4f}, {prior.coast_counts[1]:.4f}]",
             f"coast_sd_counts = [{prior.coast_sd_counts[0]:.4f}, {prior.coast_sd_counts[1]:.4f}]",
             f"acquisitions = [{prior.acquisitions[0]}, {prior.acquisitions[1]}]",
             f'source = "{src}"']
    return "\n".join(out + ([""] if out else []) + table) + "\n"
