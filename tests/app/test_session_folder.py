"""Every stage can write into one session folder by naming the folder as its output."""
from ankle_ocp.app.session_folder import SessionFolder
from tests.conftest import run_cli


def test_stages_write_standard_names_into_a_folder(tmp_path, capsys):
    d = tmp_path / "patient-007"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--home", "--confirm", "--sim-fast", "--sim-axes", "12,75,38,26", "--out", f"{d}/"], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["identify", d / "session.csv", "--out", d], capsys)
    assert rc == 0, err
    proto = tmp_path / "p.toml"
    proto.write_text('rest_s = 0.5\n[rom_deg]\ndf = 20\npf = 40\ninv = 30\nev = 15\n'
                     '[[exercise]]\nkind = "dfpf"\ndf_deg = 3\npf_deg = 3\nreps = 1\nmax_speed_dps = 20\n')
    rc, _, err = run_cli(["plan", d / "model.json", "--protocol", proto, "--out", d, "--quiet"], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["run", d / "plan.csv", "--rig", "sim", "--home", "--confirm", "--sim-fast", "--sim-axes", "12,75,38,26", "--log", d], capsys)
    assert rc == 0, err
    for name in ("session.csv", "model.json", "protocol.toml", "plan.csv", "plan.summary.json", "run_log.csv"):
        assert (d / name).exists(), name
    assert all(s["present"] for s in SessionFolder(d).stages())
    rc, _, err = run_cli(["report", d], capsys)
    assert rc == 0, err
    assert (d / "report.html").exists()
    # recorded data is never overwritten without --force
    rc, _, err = run_cli(["identify", d / "session.csv", "--out", d], capsys)
    assert rc == 2 and "--force" in err
