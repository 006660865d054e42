"""The patient model: two hinge axes (and optionally hinge points), side, and how well they are known.

Mirrors pinocchio's model/data split in spirit: :class:`PatientModel` is the immutable description
that identification writes and planning reads; computations take it as an argument. It is stored
as JSON (``schema = "ankle-ocp/model/1"``, docs/formats.md#model-json) so a clinician can open it.

Axis angles are stored in the *anatomical* frame of a right foot (X anterior, Y up, Z lateral;
the ISB frame of Wu et al. 2002), named in the file's ``frame`` field. A left foot is the mirror
image (Z → −Z; ``frame.mirrored``): :meth:`PatientModel.ttj_axis_rig` and friends give the axes in
the rig frame, where the measurements live. The file's JSON Schema is :data:`SCHEMA_FILE`.

An axis is a line, so T and −T describe the same joint. :func:`canonical_axis` returns the
representative within 90° of the nominal direction (TTJ (10°, 80°), pointing medially; STJ
(42°, 20°), anterior-superior-medial) with the elevation angle in [−90°, 90°].
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ankle_ocp import __version__, kinematics as kin
from ankle_ocp.errors import BadInput, shown

SCHEMA = "ankle-ocp/model/1"
TTJ_NOMINAL_DEG = (10.0, 80.0)
STJ_NOMINAL_DEG = (42.0, 20.0)
SIDES = ("right", "left")
#: the published JSON Schema of the model file (``schema`` = :data:`SCHEMA`)
SCHEMA_FILE = Path(__file__).with_name("formats") / "model.schema.json"
FRAME_CONVENTION = "ISB (Wu et al. 2002)"
FRAME_AXES = "X anterior, Y superior, Z lateral (right-foot anatomical)"


def frame_field(side: str) -> dict[str, Any]:
    """The model file's ``frame``: the ISB right-foot anatomical frame; a left foot is stored mirrored (z → −z)."""
    return {"convention": FRAME_CONVENTION, "axes": FRAME_AXES, "mirrored": side == "left"}


#: what reading a model without ``frame`` (written before the field existed) tells the user
NO_FRAME_NOTE = ("no 'frame' field (a model from an older ankle-ocp): read in the ISB right-foot anatomical frame, "
                 "a left foot mirrored into it, as every model is")


def canonical_axis(u: np.ndarray, nominal_deg: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    """Representative of the line ``±u`` nearest the nominal direction, and its angles in degrees."""
    u = np.asarray(u, dtype=float)
    u = u / np.linalg.norm(u)
    nominal = kin.axis_from_angles(*np.radians(nominal_deg))
    if float(u @ nominal) < 0:
        u = -u
    z, y = kin.angles_from_axis(u)
    return u, math.degrees(z), math.degrees(y)


def axis_angle_between_deg(u: np.ndarray, v: np.ndarray) -> float:
    """Angle between two *lines* (sign-free), degrees: how far an identified axis is off."""
    c = abs(float(np.dot(u, v)) / (np.linalg.norm(u) * np.linalg.norm(v)))
    return math.degrees(math.acos(min(1.0, c)))


def clinical_signs_of(ttj_rig: np.ndarray, stj_rig: np.ndarray, side: str = "right") -> np.ndarray:
    """(k, 2) signs (s_df, s_inv) of :meth:`PatientModel.clinical_signs` for k pairs of rig-frame
    unit axes (k, 3) at once: dorsiflexion raises a point anterior of the heel, inversion turns the
    sole (normal −Y) medially."""
    toe = np.array([100.0, 0.0, 0.0])
    s_df = np.where(np.cross(ttj_rig, toe)[:, 1] > 0, 1.0, -1.0)
    medial = np.array([0.0, 0.0, -1.0 if side == "right" else 1.0])
    s_inv = np.where(np.cross(stj_rig, [0.0, -1.0, 0.0]) @ medial > 0, 1.0, -1.0)
    return np.column_stack([s_df, s_inv])


@dataclass(frozen=True)
class Positions:
    """Hinge points (paper eq. 10), mm: ``ab`` in A, ``bc`` in B, ``cP`` in C; ``d_mm`` the bound on L1+L2."""

    ab_mm: tuple[float, float, float]
    bc_mm: tuple[float, float, float]
    cP_mm: tuple[float, float, float]
    d_mm: float = 75.0

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.ab_mm), np.array(self.bc_mm), np.array(self.cP_mm)


@dataclass(frozen=True)
class PatientModel:
    """What the toolkit knows about one patient's ankle (see module docstring for frames)."""

    theta_z_deg: float
    theta_y_deg: float
    phi_z_deg: float
    phi_y_deg: float
    side: str = "right"
    positions: Positions | None = None
    ttj_ci95_deg: float | None = None
    stj_ci95_deg: float | None = None
    #: everything else the file carries (samples, fit, covariance, metadata) kept verbatim
    extra: dict[str, Any] = field(default_factory=dict, compare=False)
    #: what reading the file tolerated and the user should hear (e.g. :data:`NO_FRAME_NOTE`)
    notes: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise BadInput(f"side must be one of {SIDES}, got {self.side!r}", where="side")

    def ttj_axis(self) -> np.ndarray:
        """TTJ unit axis in the anatomical (right-foot) frame."""
        return kin.axis_from_angles(*np.radians([self.theta_z_deg, self.theta_y_deg]))

    def stj_axis(self) -> np.ndarray:
        """STJ unit axis in B, anatomical (right-foot) frame."""
        return kin.axis_from_angles(*np.radians([self.phi_z_deg, self.phi_y_deg]))

    def _to_rig(self, v: np.ndarray) -> np.ndarray:
        return kin.mirror_z(v) if self.side == "left" else np.asarray(v, dtype=float)

    def ttj_axis_rig(self) -> np.ndarray:
        """TTJ axis in the rig's frame A (mirrored for a left foot)."""
        return self._to_rig(self.ttj_axis())

    def stj_axis_rig(self) -> np.ndarray:
        return self._to_rig(self.stj_axis())

    def positions_rig(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if self.positions is None:
            return None
        return tuple(self._to_rig(v) for v in self.positions.as_arrays())  # type: ignore[return-value]

    # --- kinematics in the rig frame ---------------------------------------------------------
    def foot_rotation(self, alpha_rad: float, beta_rad: float) -> np.ndarray:
        return kin.foot_rotation(self.ttj_axis_rig(), self.stj_axis_rig(), alpha_rad, beta_rad)

    def heel_position(self, alpha_rad: float, beta_rad: float) -> np.ndarray:
        pos = self.positions_rig() or DEFAULT_POSITIONS_RIG
        return kin.heel_position(self.ttj_axis_rig(), self.stj_axis_rig(), alpha_rad, beta_rad, *pos)

    def clinical_signs(self) -> tuple[float, float]:
        """Signs (s_df, s_inv) such that dorsiflexion = s_df·α and inversion = s_inv·β.

        Defined by motion (docs/formats.md#frames): dorsiflexion raises a point 100 mm anterior of the heel;
        inversion turns the sole (normal −Y) medially (−Z for a right foot, +Z in the rig frame
        for a mirrored left foot). Works for any axis sign the data produced.
        """
        s = clinical_signs_of(self.ttj_axis_rig()[None], self.stj_axis_rig()[None], self.side)[0]
        return float(s[0]), float(s[1])

    def joint_from_clinical(self, df_deg: float, inv_deg: float) -> tuple[float, float]:
        """(α, β) in degrees from dorsiflexion and inversion angles (negative = PF / EV)."""
        s_df, s_inv = self.clinical_signs()
        return s_df * df_deg, s_inv * inv_deg

    # --- file --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        ttj, tz, ty = canonical_axis(self.ttj_axis(), TTJ_NOMINAL_DEG)
        stj, pz, py = canonical_axis(self.stj_axis(), STJ_NOMINAL_DEG)
        d: dict[str, Any] = {"schema": SCHEMA, "side": self.side, "frame": frame_field(self.side)}
        d.update({k: v for k, v in self.extra.items() if k in ("patient_id", "date", "rig_id", "software_version")})
        d["ttj"] = {"theta_z_deg": tz, "theta_y_deg": ty, "axis": ttj.round(9).tolist(), "ci95_deg": self.ttj_ci95_deg}
        d["stj"] = {"phi_z_deg": pz, "phi_y_deg": py, "axis": stj.round(9).tolist(), "ci95_deg": self.stj_ci95_deg}
        for key in ("ttj", "stj"):
            d[key].update(self.extra.get(f"{key}_extra", {}))
        if self.positions is not None:
            d["positions"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.positions).items()}
            d["positions"].update(self.extra.get("positions_extra", {}))
        for k, v in self.extra.items():
            if k not in d and not k.endswith("_extra"):
                d[k] = v
        return d

    def save(self, path: str | Path, *, force: bool = True) -> None:
        path = Path(path)
        if path.exists() and not force:
            raise BadInput("exists; pass --force to overwrite", file=str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(_dumps(self.to_dict()) + "\n")
        tmp.replace(path)

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "model") -> "PatientModel":
        def need(obj: Any, key: str, where: str, kind: type | tuple = (int, float)) -> Any:
            if not isinstance(obj, dict) or key not in obj:
                raise BadInput(f"missing field {where}{key!r}", file=source, where=f"field {where}{key}")
            val = obj[key]
            if kind in ((int, float),) and (isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val)):
                raise BadInput(f"expected a finite number, got {shown(val)}", file=source, where=f"field {where}{key}")
            return val

        if not isinstance(d, dict):
            raise BadInput("expected a JSON object", file=source)
        schema = d.get("schema")
        if schema != SCHEMA:
            raise BadInput(f"schema is {shown(schema)}, expected {SCHEMA!r} (a model written by identify)", file=source, where="field schema")
        side = d.get("side", "right")
        if side not in SIDES:
            raise BadInput(f"expected one of {SIDES}, got {shown(side)}", file=source, where="field side")
        notes = ()
        frame = d.get("frame")
        if frame is None:
            notes = (NO_FRAME_NOTE,)
        elif not isinstance(frame, dict) or any(frame.get(k) != v for k, v in frame_field(side).items()):
            raise BadInput(f"expected {json.dumps(frame_field(side))} for a {side} foot (side), got "
                           f"{json.dumps(frame)[:200]}", file=source, where="field frame")
        ttj, stj = d.get("ttj"), d.get("stj")
        tz, ty = need(ttj, "theta_z_deg", "ttj."), need(ttj, "theta_y_deg", "ttj.")
        pz, py = need(stj, "phi_z_deg", "stj."), need(stj, "phi_y_deg", "stj.")
        positions = None
        if d.get("positions") is not None:
            p = d["positions"]
            vecs = []
            for key in ("ab_mm", "bc_mm", "cP_mm"):
                v = need(p, key, "positions.", list)
                if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
                    raise BadInput(f"expected three finite numbers, got {shown(v)}", file=source, where=f"field positions.{key}")
                vecs.append(tuple(float(x) for x in v))
            d_mm = p.get("d_mm", 75.0)
            if isinstance(d_mm, bool) or not isinstance(d_mm, (int, float)) or not (math.isfinite(d_mm) and d_mm > 0):
                raise BadInput(f"expected a positive number of mm, got {shown(d_mm)}", file=source, where="field positions.d_mm")
            positions = Positions(*vecs, d_mm=float(d_mm))
        for key, val in (("ttj.theta_z_deg", tz), ("stj.phi_z_deg", pz)):
            if abs(val) > 90:
                raise BadInput(f"{val:g} deg: the elevation of an axis lies in [-90, 90] deg", file=source, where=f"field {key}")
        for key, obj in (("ttj", ttj), ("stj", stj)):
            ci = obj.get("ci95_deg")
            if ci is not None and (isinstance(ci, bool) or not isinstance(ci, (int, float)) or not math.isfinite(ci) or ci < 0):
                raise BadInput(f"expected a number of degrees >= 0 or null, got {shown(ci)}", file=source,
                               where=f"field {key}.ci95_deg")
        known = {"schema", "side", "frame", "ttj", "stj", "positions"}
        extra = {k: v for k, v in d.items() if k not in known}
        extra["ttj_extra"] = {k: v for k, v in ttj.items() if k not in ("theta_z_deg", "theta_y_deg", "axis", "ci95_deg")}
        extra["stj_extra"] = {k: v for k, v in stj.items() if k not in ("phi_z_deg", "phi_y_deg", "axis", "ci95_deg")}
        if d.get("positions") is not None:
            extra["positions_extra"] = {k: v for k, v in d["positions"].items() if k not in ("ab_mm", "bc_mm", "cP_mm", "d_mm")}
        return cls(float(tz), float(ty), float(pz), float(py), side=side, positions=positions,
                   ttj_ci95_deg=ttj.get("ci95_deg"), stj_ci95_deg=stj.get("ci95_deg"), extra=extra, notes=notes)

    @classmethod
    def load(cls, path: str | Path) -> "PatientModel":
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise BadInput("no such file", file=str(path)) from None
        except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
            raise BadInput(f"cannot read model file ({exc.__class__.__name__})", file=str(path)) from None
        try:
            data = json.loads(text)
        except RecursionError:
            raise BadInput("not a model JSON (nested too deeply)", file=str(path)) from None
        except json.JSONDecodeError as exc:
            raise BadInput(f"not valid JSON ({exc.msg})", file=str(path), where=f"line {exc.lineno}") from None
        return cls.from_dict(data, source=str(path))


#: Hinge points of the paper's simulation model (b = (0,75,0), c = (0,45,0), P at the origin), rig frame.
DEFAULT_POSITIONS = Positions((0.0, 75.0, 0.0), (0.0, -30.0, 0.0), (0.0, -45.0, 0.0), 75.0)
DEFAULT_POSITIONS_RIG = DEFAULT_POSITIONS.as_arrays()


def rig_axes(axes: tuple[float, float, float, float], side: str) -> tuple[float, float, float, float]:
    """Anatomical axis angles of ``side`` → the same axes in the rig frame (a left foot mirrors Z)."""
    m = PatientModel(*axes, side=side)
    out = []
    for u in (m.ttj_axis_rig(), m.stj_axis_rig()):
        z, y = kin.angles_from_axis(np.asarray(u))
        out += [math.degrees(z), math.degrees(y)]
    return tuple(out)  # type: ignore[return-value]


def today() -> str:
    return _dt.date.today().isoformat()


def record_metadata(patient_id: str | None = None, rig_id: str | None = None) -> dict[str, str]:
    """Provenance stored in every model file: pseudonymous patient id, date, rig, software version."""
    return {"patient_id": patient_id or "anonymous", "date": today(), "rig_id": rig_id or "unknown",
            "software_version": f"ankle-ocp {__version__}"}


def check_compatibility(model: PatientModel, *, side: str | None = None, rig_id: str | None = None) -> list[str]:
    """Warnings (not errors) when a model is used on another side or another rig than it was made for."""
    warnings = []
    if side is not None and side != model.side:
        warnings.append(f"model was identified for the {model.side} foot, but the {side} foot is in the rig")
    made_on = model.extra.get("rig_id")
    if rig_id is not None and made_on not in (None, "unknown") and made_on != rig_id:
        warnings.append(f"model was identified on rig {made_on!r}, this is rig {rig_id!r}")
    return warnings


def model_hash(model: PatientModel) -> str:
    """sha256 of a canonical serialisation of what moves the foot: the axes (canonical angles,
    9 decimals), the side and the hinge points. Uncertainty, samples and metadata are left out."""
    _, tz, ty = canonical_axis(model.ttj_axis(), TTJ_NOMINAL_DEG)
    _, pz, py = canonical_axis(model.stj_axis(), STJ_NOMINAL_DEG)
    d: dict[str, Any] = {"side": model.side, "ttj": [round(tz, 9) + 0.0, round(ty, 9) + 0.0],
                         "stj": [round(pz, 9) + 0.0, round(py, 9) + 0.0], "positions": None}
    if model.positions is not None:
        d["positions"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(model.positions).items()}
    text = json.dumps(d, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


#: Plausible canonical axis angles (deg), anatomical frame: the anatomy prior's observed ranges
#: (anatomy.py: STJ inclination 20.5-68.5, medial deviation 4-47; TTJ 74-94 deg from vertical,
#: ~6 +- 7 deg transverse rotation) widened by a margin of >= 25 deg on every side.
PLAUSIBLE_DEG = {"ttj.theta_z_deg": (-30.0, 50.0), "ttj.theta_y_deg": (40.0, 130.0),
                 "stj.phi_z_deg": (-10.0, 90.0), "stj.phi_y_deg": (-25.0, 75.0)}
#: TTJ and STJ closer than this (deg) cannot be told apart: the exercises would not separate.
MIN_AXIS_SEPARATION_DEG = 20.0
#: A 95% cone wider than this: the axis could be 15 deg off, i.e. an exercise of 30 deg about the
#: planned axis could move the foot ~8 deg (30·sin 15°) about an unintended one, as large as the
#: ROM margins the protocols leave; such a model must be re-identified, not exercised.
MAX_CI95_DEG = 15.0


def physical_problem(model: PatientModel, exercise: bool = True) -> str | None:
    """Why ``model`` is not a physical ankle (one line), or None when it is plausible. Without
    ``exercise`` (a model that only bounds an acquisition) wide cones are allowed."""
    _, tz, ty = canonical_axis(model.ttj_axis(), TTJ_NOMINAL_DEG)
    _, pz, py = canonical_axis(model.stj_axis(), STJ_NOMINAL_DEG)
    raw = {"ttj.theta_z_deg": model.theta_z_deg, "ttj.theta_y_deg": model.theta_y_deg,
           "stj.phi_z_deg": model.phi_z_deg, "stj.phi_y_deg": model.phi_y_deg}
    canon = {"ttj.theta_z_deg": tz, "ttj.theta_y_deg": ty, "stj.phi_z_deg": pz, "stj.phi_y_deg": py}
    for key, (lo, hi) in PLAUSIBLE_DEG.items():
        if abs(raw[key]) > 360.0:
            return f"field {key} = {raw[key]:g} deg is not an axis angle (|angle| <= 360 deg)"
        if not lo <= canon[key] <= hi:
            return (f"field {key} = {canon[key]:.1f} deg is outside the plausible range [{lo:g}, {hi:g}] deg "
                    "(anatomy prior's range plus a wide margin)")
    sep = axis_angle_between_deg(model.ttj_axis(), model.stj_axis())
    if sep < MIN_AXIS_SEPARATION_DEG:
        return f"TTJ and STJ are {sep:.1f} deg apart (nearly parallel; at least {MIN_AXIS_SEPARATION_DEG:g} deg expected)"
    for key, ci in (("ttj.ci95_deg", model.ttj_ci95_deg), ("stj.ci95_deg", model.stj_ci95_deg)):
        if exercise and ci is not None and ci > MAX_CI95_DEG:
            return (f"field {key} = {ci:g} deg: the axis is too uncertain to exercise about "
                    f"(at most {MAX_CI95_DEG:g} deg; re-identify)")
    return None


def check_physical(model: PatientModel, source: str = "model", exercise: bool = True) -> PatientModel:
    """``model``, or :class:`BadInput` naming ``source`` when it is not a physical ankle."""
    problem = physical_problem(model, exercise)
    if problem is not None:
        raise BadInput(f"not a physical ankle model: {problem}", file=source)
    return model


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _dumps(d: dict[str, Any]) -> str:
    """The model JSON, indented, with one line per sample: json's indenting encoder is pure
    Python (seconds for 100,000 samples), its compact one is C, so the per-sample list is
    encoded compactly and spliced in. Same content as ``json.dumps(d, indent=2)``."""
    samples = d.get("samples")
    if not isinstance(samples, list) or not samples:
        return json.dumps(d, indent=2, default=_json_default)
    marker = "\u0000samples\u0000"
    text = json.dumps({**d, "samples": marker}, indent=2, default=_json_default)
    enc = json.JSONEncoder(default=_json_default)
    compact = enc.encode(samples)                 # "[{...}, {...}]" in one call of the C encoder
    if compact.count("}, {") == len(samples) - 1 and all(isinstance(s, dict) for s in samples):
        body = "[\n    " + compact[1:-1].replace("}, {", "},\n    {") + "\n  ]"
    else:                                         # a "}, {" inside a value: one sample at a time
        body = "[\n    " + ",\n    ".join(map(enc.encode, samples)) + "\n  ]"
    return text.replace(json.dumps(marker), body, 1)
