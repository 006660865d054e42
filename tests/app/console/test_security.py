"""The console's guards, through its ASGI app (Starlette's TestClient, no browser): bind rules and
the start-up token, CSRF on every POST and never motion by GET, Host and Origin (the WebSocket
too), downloads that come from the record's store and cannot leave it, one controller at a time, a
stale page refused, protocols that cannot be saved beyond the record's ROM, and no patient data
beyond the pseudonymous code in the logs."""
from __future__ import annotations

import logging
import os
import re

import pytest
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from ankle_ocp.app.console.security import COOKIE, is_loopback, parse_bind, safe_file
from ankle_ocp.app.console.server import Console, ConsoleConfig, build_app
from ankle_ocp.app.pipeline import RigSpec
from ankle_ocp.errors import BadInput
from ankle_ocp.rom import Rom
from tests.app.console.conftest import AXES, write_visit_model

PORT = 8765
HOST = f"127.0.0.1:{PORT}"
ORIGIN = f"http://{HOST}"
ROM = Rom(20, 40, 30, 15)


def make_console(tmp_path, host="127.0.0.1", login_required=False, db=None, rig=None) -> Console:
    cfg = ConsoleConfig(host=host, port=PORT, rig=rig or RigSpec("sim", AXES, state_dir=str(tmp_path / "state")),
                        work=tmp_path / "work", token="s3cret-token", login_required=login_required,
                        db=db or str(tmp_path / "record" / "record.sqlite"))
    return Console(cfg)


def _client(tmp_path, host="127.0.0.1", login_required=False, **kw):
    console = make_console(tmp_path, host, login_required, **kw)
    client = TestClient(build_app(console), base_url=f"http://{host}:{PORT}", raise_server_exceptions=False)
    return console, client


def open_visit(console: Console, pid: str = "P0001", rom: Rom | None = ROM, model: bool = True) -> int:
    """A patient in the record with an open visit on the console; with ``model`` the visit's model
    (the twin's patient) is identified and registered, as the designed session leaves it."""
    rec = console.record()
    if not any(p.pid == pid for p in rec.patients()):
        rec.add_patient(pid, "right", rom=rom)
    n = console.work.new(pid, [v.number for v in rec.visits(pid)])
    if model:
        rec.register_session_folder(pid, write_visit_model(console.work.root, pid, n).parent)
    return n


def _page(client, path="/patients"):
    """A page: its CSRF token and page id (as the browser reads them from the meta tags)."""
    html = client.get(path).text
    csrf = re.search(r'name="csrf" content="([^"]+)"', html).group(1)
    tab = re.search(r'name="tab" content="([^"]+)"', html).group(1)
    return csrf, tab


def _ws(client, origin=ORIGIN, host=HOST) -> dict:
    """A WebSocket's headers as a browser sends them (the TestClient adds neither Host nor the cookie)."""
    h = {"Host": host, "Cookie": f"{COOKIE}={client.cookies.get(COOKIE)}"}
    return {**h, "Origin": origin} if origin else h


def _post(client, path, csrf, body, origin=ORIGIN):
    return client.post(path, json=body, headers={"X-CSRF-Token": csrf, "Origin": origin})


def test_bind_rules():
    assert parse_bind("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_bind("[::1]:9000") == ("::1", 9000)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")
    for bad in ("8765", "127.0.0.1", "host:80", "127.0.0.1:99999", "127.0.0.1:http"):
        with pytest.raises(BadInput, match="--bind"):
            parse_bind(bad)


def test_another_address_needs_the_token_and_is_refused_without(tmp_path):
    _, client = _client(tmp_path, host="10.1.2.3", login_required=True)
    h = {"Host": f"10.1.2.3:{PORT}"}
    r = client.get("/patients", headers=h, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login"
    assert client.get("/api/state", headers=h).status_code == 401
    r = client.get("/files/P0001/1/model.json", headers=h, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login"
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/ws?tab=x", headers=_ws(client, f"http://10.1.2.3:{PORT}", h["Host"])) as ws:
            ws.receive_text()
    r = client.post("/login", data={"token": "wrong"}, headers={**h, "Origin": f"http://10.1.2.3:{PORT}"})
    assert r.status_code == 401 and "wrong token" in r.text
    r = client.post("/login", data={"token": "s3cret-token"}, headers={**h, "Origin": f"http://10.1.2.3:{PORT}"},
                    follow_redirects=False)
    assert r.status_code == 303
    assert client.get("/patients", headers=h).status_code == 200
    assert client.get("/api/state", headers=h).status_code == 200


def test_the_serve_command_prints_the_token_only_beyond_loopback(tmp_path):
    import subprocess, sys                                    # noqa: E401 - a short subprocess check
    from tests.app.console.conftest import start_server
    s = start_server(tmp_path, bind="127.0.0.1:0")
    try:
        out = (tmp_path / "serve.out").read_text()
        assert "this computer only" in out and "token" not in out
    finally:
        s.stop()
    r = subprocess.run([sys.executable, "-m", "ankle_ocp", "serve", "--bind", "localhost"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "--bind: expected HOST:PORT" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "ankle_ocp", "serve", "--rig", "/dev/ttyNONE", "--sim-axes", "1,2,3,4"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--sim-axes" in r.stderr and "Traceback" not in r.stderr


def _serve_refused(tmp_path, *args) -> str:
    import subprocess, sys                                    # noqa: E401 - a short subprocess check
    r = subprocess.run([sys.executable, "-m", "ankle_ocp", "serve", "--db", str(tmp_path / "r.sqlite"), *args],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    return r.stderr


def _lan_address() -> str | None:
    """This computer's address on its network (the route to a documentation address), or None."""
    import socket
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))                       # no packet is sent
            addr = s.getsockname()[0]
    except OSError:
        return None
    return None if addr.startswith("127.") else addr


def _self_signed(tmp_path, ip: str) -> tuple[str, str]:
    import shutil, subprocess                                 # noqa: E401 - a short subprocess check
    if shutil.which("openssl") is None:
        pytest.skip("no openssl program to make a test certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", f"/CN={ip}", "-addext", f"subjectAltName=IP:{ip}"],
                   check=True, capture_output=True, timeout=60)
    return str(cert), str(key)


def test_beyond_loopback_the_console_is_https_unless_told_otherwise(tmp_path):
    import ssl
    import httpx
    from tests.app.console.conftest import start_server
    ip = _lan_address()
    if ip is None:
        pytest.skip("this computer has no network address besides loopback")
    assert "every address at once" in _serve_refused(tmp_path, "--bind", "0.0.0.0:0")
    err = _serve_refused(tmp_path, "--bind", f"{ip}:0")
    assert "--bind" in err and "in clear" in err and "--tls-cert" in err and "--insecure-http" in err
    assert "no such file" in _serve_refused(tmp_path, "--bind", f"{ip}:0", "--tls-cert", str(tmp_path / "none.pem"),
                                            "--tls-key", str(tmp_path / "none.pem"))
    (tmp_path / "bad.pem").write_text("not a certificate\n")
    assert "not a PEM certificate" in _serve_refused(tmp_path, "--bind", f"{ip}:0", "--tls-cert",
                                                     str(tmp_path / "bad.pem"), "--tls-key", str(tmp_path / "bad.pem"))
    assert "give both" in _serve_refused(tmp_path, "--bind", f"{ip}:0", "--tls-cert", str(tmp_path / "bad.pem"))
    cert, key = _self_signed(tmp_path, ip)
    (tmp_path / "tls").mkdir(); (tmp_path / "plain").mkdir()
    s = start_server(tmp_path / "tls", bind=f"{ip}:0", extra=["--tls-cert", cert, "--tls-key", key])
    try:
        out = (tmp_path / "tls" / "serve.out").read_text()
        assert s.url.startswith(f"https://{ip}:") and "in clear" not in out
        token = out.split("login?token=", 1)[1].split()[0]
        with httpx.Client(base_url=s.url, verify=ssl.create_default_context(cafile=cert),
                          follow_redirects=False) as client:
            r = client.get("/patients")                                  # the login first, over TLS
            assert r.status_code == 303 and "; Secure" in r.headers["set-cookie"], r.headers
            assert client.get(f"/login?token={token}").status_code == 303
            assert client.get("/patients").status_code == 200
        with pytest.raises(httpx.HTTPError):                             # plain HTTP is not answered
            httpx.get(s.url.replace("https://", "http://") + "patients", timeout=5)
    finally:
        s.stop()
    s = start_server(tmp_path / "plain", bind=f"{ip}:0", extra=["--insecure-http"])
    try:
        assert "in clear" in (tmp_path / "plain" / "serve.out").read_text() and s.url.startswith("http://")
        r = httpx.get(s.url + "patients", follow_redirects=False, timeout=10)
        assert r.status_code == 303 and "Secure" not in r.headers["set-cookie"]
    finally:
        s.stop()


def test_posts_need_the_csrf_token_and_this_origin_and_motion_is_never_a_get(tmp_path):
    console, client = _client(tmp_path)
    csrf, tab = _page(client)
    assert _post(client, "/api/lease", csrf, {"tab": tab}).status_code == 200
    r = client.post("/api/lease", json={"tab": tab}, headers={"Origin": ORIGIN})
    assert r.status_code == 403 and "CSRF" in r.json()["error"]
    assert _post(client, "/api/lease", "forged", {"tab": tab}).status_code == 403
    assert _post(client, "/api/lease", csrf, {"tab": tab}, origin="http://evil.example").status_code == 403
    assert client.post("/api/lease", json={"tab": tab}, headers={"X-CSRF-Token": csrf}).status_code == 403   # no Origin
    r = client.post("/patients", data={"pid": "P0001", "side": "right", "df": "20", "pf": "40", "inv": "30", "ev": "15"},
                    headers={"Origin": ORIGIN})                                   # a form without its csrf field
    assert r.status_code == 403 and console.record().patients() == []
    for path in ("/api/run", "/api/home", "/api/stop", "/api/plan", "/api/lease", "/api/session", "/api/check"):
        assert client.get(path).status_code == 405, path
    assert not console.runner.active


def test_host_header_and_websocket_origin_are_checked(tmp_path):
    _, client = _client(tmp_path)
    assert client.get("/patients", headers={"Host": "evil.example:8765"}).status_code == 421   # DNS rebinding
    csrf, tab = _page(client)
    for origin in ("http://evil.example", f"http://localhost.evil.example:{PORT}", None):
        with pytest.raises(WebSocketDisconnect):
            with client.websocket_connect(f"/ws?tab={tab}", headers=_ws(client, origin)) as ws:
                ws.receive_text()
    with client.websocket_connect(f"/ws?tab={tab}", headers=_ws(client)) as ws:
        assert '"type": "state"' in ws.receive_text()
    with pytest.raises(WebSocketDisconnect):                  # a page id this session was never given
        with client.websocket_connect("/ws?tab=made-up", headers=_ws(client)) as ws:
            ws.receive_text()


def test_downloads_come_from_the_records_store_and_cannot_leave_it(tmp_path):
    console, client = _client(tmp_path)
    with client:                                              # (the app's lifespan: the folder of visits made)
        n = open_visit(console)
        folder = console.work.folder("P0001", n)
        (folder / "notes.txt").write_text("not registered: the record keeps no such file of a visit\n")
        console.record().register_session_folder("P0001", folder)
        secret = tmp_path / "secret.txt"
        secret.write_text("outside the store")
        os.symlink(secret, folder / "link.txt")
        r = client.get("/files/P0001/1/model.json")
        assert r.status_code == 200 and abs(r.json()["ttj"]["theta_z_deg"] - AXES[0]) < 1e-9
        for path in ("/files/../secret.txt", "/files/P0001/../../secret.txt", "/files/%2e%2e/secret.txt",
                     "/files/P0001/1/..%2f..%2f..%2fsecret.txt", "/files//etc/passwd", "/files/%2Fetc%2Fpasswd",
                     "/files/P0001/1/link.txt", "/files/P0001/1/model.json%00.txt", "/files/P0001",
                     "/files/P0001\\..\\..\\secret.txt", "/files/P0001/1/notes.txt", "/files/P0001/2/model.json",
                     "/files/P0002/1/model.json", "/files/P0001/1/%2e%2e", "/reports/P0001/9", "/reports/..%2f/1"):
            r = client.get(path)
            assert r.status_code in (400, 404), path
            assert "outside the store" not in r.text and "root:" not in r.text and "not registered" not in r.text, path
        # a stored file replaced by a symbolic link out of the store: refused, not followed
        sha = console.record().visit_files("P0001", 1)["model.json"]
        stored = console.record().file_path(sha)
        stored.unlink()
        os.symlink(secret, stored)
        r = client.get("/files/P0001/1/model.json")
        assert r.status_code == 400 and "outside the store" not in r.text
    with pytest.raises(BadInput):
        safe_file(console.record().store.root, "ab/../../../secret.txt")


def test_the_lease_passes_only_to_a_reloaded_page_of_the_same_browser_once_the_old_one_is_silent():
    from ankle_ocp.app.console.lease import DEADMAN_S, LAPSE_S, Lease, LeaseRefused
    now = [0.0]
    lease = Lease(clock=lambda: now[0])
    lease.take("s1", "t1", "page t1")
    for sid, tab in (("s1", "t2"), ("s2", "t3")):
        with pytest.raises(LeaseRefused, match="controlled by page t1"):
            lease.take(sid, tab, "other")
    now[0] += DEADMAN_S + 0.1                                   # t1's heartbeat silent (its page reloaded or closed)
    with pytest.raises(LeaseRefused):
        lease.take("s2", "t3", "another browser")               # another browser waits for the lapse
    with pytest.raises(LeaseRefused):
        lease.take("s1", "t2", "reloaded", moving=True)         # never while the rig moves
    assert lease.take("s1", "t2", "reloaded").tab == "t2"       # the same browser's new page
    assert not lease.beat("s1", "t1") and lease.holds("s1", "t2")
    now[0] += LAPSE_S + 0.1
    assert lease.take("s2", "t3", "another browser").tab == "t3"


def test_one_controller_at_a_time_and_a_stale_page_is_refused(tmp_path):
    console, client = _client(tmp_path)
    with client:
        n = open_visit(console)
        csrf, tab1 = _page(client)
        _, tab2 = _page(client)                                   # a second tab of the same browser
        assert _post(client, "/api/lease", csrf, {"tab": tab1}).status_code == 200
        r = _post(client, "/api/lease", csrf, {"tab": tab2})
        assert r.status_code == 409 and "controlled by page" in r.json()["error"] and r.json()["lease"]["since"]
        r = _post(client, "/api/run", csrf, {"tab": tab2, "pid": "P0001", "visit": n, "plan_id": "x"})
        assert r.status_code == 409 and "does not control the rig" in r.json()["error"]
        # a plan, then a page still holding an older plan's id
        proto = {"rest_s": "1", "exercise": [{"kind": "dfpf", "df_deg": "5", "pf_deg": "5", "reps": "1",
                                              "max_speed_dps": "20"}]}
        assert _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "p1", "protocol": proto}).status_code == 200
        r = _post(client, "/api/plan", csrf, {"tab": tab1, "pid": "P0001", "visit": n, "name": "p1"})
        assert r.status_code == 200, r.text
        plan_id = r.json()["plan_id"]
        # (the page's heartbeat, which a browser sends every 100 ms: a plan on a loaded machine can take longer
        # than the lease's 5 s lapse)
        assert _post(client, "/api/lease", csrf, {"tab": tab1}).status_code == 200
        r = _post(client, "/api/run", csrf, {"tab": tab1, "pid": "P0001", "visit": n, "plan_id": "sha256:older"})
        body = r.json()
        assert r.status_code == 409 and "older plan" in body["error"] and body["plan_id"] == plan_id
        assert body["type"] == "state" and body["lease"]["who"].startswith("page ") and body["motion"] is None
        assert not console.runner.active and not list(console.work.folder("P0001", n).glob("run_log*"))


def test_protocol_fields_are_named_and_nothing_beyond_the_records_rom_is_saved(tmp_path):
    console, client = _client(tmp_path)
    with client:
        open_visit(console)
        csrf, _ = _page(client)
        base = {"kind": "dfpf", "df_deg": "10", "pf_deg": "10", "reps": "2", "max_speed_dps": "20"}
        for change, field, words in (({"df_deg": "25"}, "exercise[1].df_deg", "exceeds rom_deg.df = 20"),
                                     ({"df_deg": "ten"}, "exercise[1].df_deg", "expected a number, found 'ten'"),
                                     ({"df_deg": "nan"}, "exercise[1].df_deg", "expected a finite number"),
                                     ({"reps": "2.5"}, "exercise[1].reps", "whole number"),
                                     ({"max_speed_dps": "900"}, "exercise[1].max_speed_dps", "not physical"),
                                     ({"kind": "jump"}, "exercise[1].kind", "unknown exercise kind")):
            proto = {"rest_s": "2", "exercise": [{**base, **change}]}
            r = _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "bad", "protocol": proto})
            assert r.status_code == 400 and r.json()["field"] == field and words in r.json()["error"], (change, r.text)
        assert console.record().protocols("P0001") == []
        proto = {"rest_s": "2", "exercise": [base]}
        assert _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "ok", "protocol": proto}).status_code == 200
        # the ROM measured narrower since the page was loaded: the same protocol is now refused by the record
        console.record().record_rom("P0001", Rom(8, 40, 30, 15))
        r = _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "ok", "protocol": proto})
        assert r.status_code == 400 and "exceeds rom_deg.df = 8" in r.json()["error"]
        assert [(p.name, p.versions) for p in console.record().protocols("P0001")] == [("ok", 1)]


def test_patient_add_refuses_names_and_logs_only_the_code(tmp_path, caplog):
    console, client = _client(tmp_path)
    csrf, _ = _page(client)
    caplog.set_level(logging.INFO, logger="ankle_ocp.console")
    form = {"csrf": csrf, "side": "right", "df": "20", "pf": "40", "inv": "30", "ev": "15"}
    r = client.post("/patients", data={**form, "pid": "Jane Doe"}, headers={"Origin": ORIGIN})
    assert r.status_code == 400 and "pseudonymous" in r.text
    r = client.post("/patients", data={**form, "pid": "JaneDoe"}, headers={"Origin": ORIGIN})
    assert r.status_code == 400 and "looks like a name" in r.text
    r = client.post("/patients", data={**form, "pid": "P0042", "df": "abc"}, headers={"Origin": ORIGIN})
    assert r.status_code == 400 and "df: expected a number" in r.text
    r = client.post("/patients", data={**form, "pid": "P0042"}, headers={"Origin": ORIGIN}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/patients/P0042"
    assert [p.pid for p in console.record().patients()] == ["P0042"]
    assert console.record().current_rom("P0042") == Rom(20, 40, 30, 15)
    assert "Jane" not in caplog.text and "P0042" in caplog.text
    assert client.get("/patients/P9999").status_code == 404
    r = client.get("/patients/..%2f..%2fetc")
    assert r.status_code in (400, 404) and "Traceback" not in r.text
