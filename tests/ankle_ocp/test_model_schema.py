"""The model JSON's published JSON Schema (ankle_ocp/formats/model.schema.json) and its ``frame`` field.

Every model ``identify`` writes validates against the schema (with the ``jsonschema`` package, a test
dependency); bad models fail both the schema and the reader; a model from before ``frame`` still reads.
"""
import copy
import json

import jsonschema
import pytest

from ankle_ocp.errors import BadInput
from ankle_ocp.model import NO_FRAME_NOTE, SCHEMA_FILE, PatientModel
from tests.conftest import run_cli
from tests.helpers import schema_errors

SHORT_PROTOCOL = ('rest_s = 0.2\n[rom_deg]\ndf = 20\npf = 40\ninv = 30\nev = 15\n[[exercise]]\n'
                  'kind = "dfpf"\ndf_deg = 3\npf_deg = 3\nreps = 1\nmax_speed_dps = 20\n')


def test_the_schema_is_a_valid_draft_2020_12_schema():
    jsonschema.Draft202012Validator.check_schema(json.loads(SCHEMA_FILE.read_text()))


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """Models written by identify: a right foot with hinge points, a left foot without."""
    d = tmp_path_factory.mktemp("schema")
    out = {}
    for side, extra in (("right", ["--positions"]), ("left", [])):
        rc = run_cli(["simulate", "--axes", "12,76,40,24", "--side", side, "--seed", "3", *extra,
                      "--out", d / f"{side}.csv"], _NoCapture())[0]
        assert rc == 0
        rc = run_cli(["identify", d / f"{side}.csv", "--side", side, "--out", d / f"{side}.json"], _NoCapture())[0]
        assert rc == 0
        out[side] = json.loads((d / f"{side}.json").read_text())
    return out


class _NoCapture:   # run_cli wants capsys; a module fixture has none
    def readouterr(self):
        return type("R", (), {"out": "", "err": ""})()


@pytest.mark.parametrize("side", ["right", "left"])
def test_identify_writes_a_model_the_schema_accepts_with_its_frame(identified, side):
    d = identified[side]
    assert schema_errors(d) == []
    assert d["frame"] == {"convention": "ISB (Wu et al. 2002)",
                          "axes": "X anterior, Y superior, Z lateral (right-foot anatomical)",
                          "mirrored": side == "left"}
    assert ("positions" in d) == (side == "right")


BAD = [
    ("missing ttj", lambda d: d.pop("ttj"), "ttj"),
    ("side", lambda d: d.update(side="up"), "side"),
    ("left foot not mirrored", lambda d: d["frame"].update(mirrored=False), "frame"),
    ("another frame", lambda d: d["frame"].update(convention="Grood & Suntay"), "frame"),
    ("elevation", lambda d: d["ttj"].update(theta_z_deg=120), "ttj.theta_z_deg"),
    ("angle as text", lambda d: d["stj"].update(phi_y_deg="22"), "stj.phi_y_deg"),
    ("negative cone", lambda d: d["stj"].update(ci95_deg=-1), "stj.ci95_deg"),
    ("two-element hinge point", lambda d: d.update(positions={"ab_mm": [0, 75], "bc_mm": [0, -30, 0],
                                                              "cP_mm": [0, -45, 0]}), "positions.ab_mm"),
    ("zero bound", lambda d: d.update(positions={"ab_mm": [0, 75, 0], "bc_mm": [0, -30, 0], "cP_mm": [0, -45, 0],
                                                 "d_mm": 0}), "positions.d_mm"),
    ("schema", lambda d: d.update(schema="ankle-ocp/model/2"), "schema"),
]


@pytest.mark.parametrize("what,edit,field", BAD, ids=[b[0] for b in BAD])
def test_bad_models_fail_the_schema_and_the_reader_alike(identified, what, edit, field):
    d = copy.deepcopy(identified["left"])
    edit(d)
    assert schema_errors(d), what
    with pytest.raises(BadInput) as exc:
        PatientModel.from_dict(d, source="m.json")
    assert field in str(exc.value)


def test_a_model_without_frame_still_reads_with_a_note_and_is_upgraded(identified, tmp_path, capsys):
    d = copy.deepcopy(identified["left"])
    del d["frame"]
    assert schema_errors(d) == []                      # older files stay valid
    (tmp_path / "old.json").write_text(json.dumps(d))
    model = PatientModel.load(tmp_path / "old.json")
    assert model.notes == (NO_FRAME_NOTE,)
    assert model == PatientModel.from_dict(identified["left"])
    rc, _, err = run_cli(["export-urdf", tmp_path / "old.json", "--out", tmp_path / "old.urdf"], capsys)
    assert rc == 0 and "no 'frame' field" in err
    (tmp_path / "p.toml").write_text(SHORT_PROTOCOL)
    rc, _, err = run_cli(["plan", tmp_path / "old.json", "--protocol", tmp_path / "p.toml", "--out",
                          tmp_path / "p.csv", "--quiet"], capsys)
    assert rc == 0 and "no 'frame' field" in err, err
    model.save(tmp_path / "new.json")
    assert json.loads((tmp_path / "new.json").read_text())["frame"]["mirrored"] is True
