"""Several sessions identified together: each one's own axes and cones are recorded beside the
combined ones, and the report shows them session by session."""
import json

from ankle_ocp.app.report import build_report
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from tests.conftest import run_cli
from tests.helpers import schema_errors

HIDDEN = "12,75,38,26"


def test_combined_sessions_record_and_report_each_sessions_axes(tmp_path, capsys):
    d = tmp_path / "s"
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for path, pattern, seed in ((a, "paper", 1), (b, "grid:14:4", 7)):
        rc, _, err = run_cli(["simulate", "--axes", HIDDEN, "--pattern", pattern, "--noise-deg", "0.05",
                              "--seed", seed, "--out", path], capsys)
        assert rc == 0, err
    rc, _, err = run_cli(["identify", a, b, "--out", d / "model.json"], capsys)
    assert rc == 0, err
    doc = json.loads((d / "model.json").read_text())
    assert schema_errors(doc) == []
    assert schema_errors({**doc, "sessions": [{"source": "a.csv"}]})          # n_samples missing
    combined = PatientModel.load(d / "model.json")
    assert [e["source"] for e in doc["sessions"]] == [str(a), str(b)]
    assert [e["n_samples"] for e in doc["sessions"]] == [16, 16]
    for e in doc["sessions"]:
        for key, u in (("ttj", combined.ttj_axis()), ("stj", combined.stj_axis())):
            alone = PatientModel(e["ttj"]["theta_z_deg"], e["ttj"]["theta_y_deg"], e["stj"]["phi_z_deg"],
                                 e["stj"]["phi_y_deg"])
            v = alone.ttj_axis() if key == "ttj" else alone.stj_axis()
            assert abs(axis_angle_between_deg(u, v) - e[key]["to_combined_deg"]) < 1e-9
            assert e[key]["ci95_deg"] > 0
    # twice the samples: the combined cones are narrower than either session's alone
    assert combined.ttj_ci95_deg < min(e["ttj"]["ci95_deg"] for e in doc["sessions"])
    assert combined.stj_ci95_deg < min(e["stj"]["ci95_deg"] for e in doc["sessions"])
    html = build_report(d)
    assert "Session by session" in html and html.count(str(a)) >= 1 and str(b) in html
    rc, _, err = run_cli(["identify", a, "--out", tmp_path / "one.json"], capsys)
    assert rc == 0 and "sessions" not in json.loads((tmp_path / "one.json").read_text())
