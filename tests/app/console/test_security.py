"""The console's guards, through its ASGI app (Starlette's TestClient, no browser): bind rules and
the start-up token, CSRF on every POST and never motion by GET, Host and Origin (the WebSocket
too), downloads that cannot leave the store, one controller at a time, a stale page refused, and
no patient data beyond the pseudonymous code in the logs."""
from __future__ import annotations

import logging
import os
import re

import pytest
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from ankle_ocp.app.console.adapter import RigSpec
from ankle_ocp.app.console.security import COOKIE, is_loopback, parse_bind, safe_file
from ankle_ocp.app.console.server import Console, ConsoleConfig, build_app
from ankle_ocp.app.console.store import ConsoleStore
from ankle_ocp.errors import BadInput
from ankle_ocp.rom import Rom
from tests.app.console.conftest import write_visit_model

PORT = 8765
HOST = f"127.0.0.1:{PORT}"
ORIGIN = f"http://{HOST}"


def _client(tmp_path, host="127.0.0.1", login_required=False):
    cfg = ConsoleConfig(host=host, port=PORT, rig=RigSpec("sim", state_dir=str(tmp_path / "state")),
                        store=tmp_path / "store", token="s3cret-token", login_required=login_required)
    console = Console(cfg)
    client = TestClient(build_app(console), base_url=f"http://{host}:{PORT}", raise_server_exceptions=False)
    return console, client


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
    r = client.get("/files/x/visit-1/model.json", headers=h, follow_redirects=False)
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
    import subprocess, sys, time                              # noqa: E401 - a short subprocess check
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
    del time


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
    assert r.status_code == 403 and not (tmp_path / "store" / "P0001").exists()
    for path in ("/api/run", "/api/home", "/api/stop", "/api/plan", "/api/lease"):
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


def test_downloads_cannot_leave_the_store(tmp_path):
    _, client = _client(tmp_path)
    store = ConsoleStore(tmp_path / "store")
    store.ensure()
    store.add_patient("P0001", "right", Rom())
    store.new_visit("P0001")
    write_visit_model(store.root, "P0001", 1)
    secret = tmp_path / "secret.txt"
    secret.write_text("outside the store")
    os.symlink(secret, store.root / "P0001" / "visit-1" / "link.txt")
    assert client.get("/files/P0001/visit-1/model.json").status_code == 200
    for path in ("/files/../secret.txt", "/files/P0001/../../secret.txt", "/files/%2e%2e/secret.txt",
                 "/files/P0001/visit-1/..%2f..%2f..%2fsecret.txt", "/files//etc/passwd", "/files/%2Fetc%2Fpasswd",
                 "/files/P0001/visit-1/link.txt", "/files/P0001/visit-1/model.json%00.txt", "/files/P0001",
                 "/files/P0001\\..\\..\\secret.txt"):
        r = client.get(path)
        assert r.status_code in (400, 404), path
        assert "outside the store" not in r.text and "root:" not in r.text, path
    with pytest.raises(BadInput):
        safe_file(store.root, "P0001/visit-1/../../../secret.txt")


def test_one_controller_at_a_time_and_a_stale_page_is_refused(tmp_path):
    console, client = _client(tmp_path)
    store = ConsoleStore(tmp_path / "store")
    store.ensure()
    store.add_patient("P0001", "right", Rom(20, 40, 30, 15))
    store.new_visit("P0001")
    csrf, tab1 = _page(client)
    _, tab2 = _page(client)                                   # a second tab of the same browser
    assert _post(client, "/api/lease", csrf, {"tab": tab1}).status_code == 200
    r = _post(client, "/api/lease", csrf, {"tab": tab2})
    assert r.status_code == 409 and "controlled by page" in r.json()["error"] and r.json()["lease"]["since"]
    r = _post(client, "/api/run", csrf, {"tab": tab2, "pid": "P0001", "visit": 1, "plan_id": "x"})
    assert r.status_code == 409 and "does not control the rig" in r.json()["error"]
    # a plan, then a page still holding an older plan's id
    write_visit_model(store.root, "P0001", 1)
    proto = {"rest_s": "1", "exercise": [{"kind": "dfpf", "df_deg": "5", "pf_deg": "5", "reps": "1", "max_speed_dps": "20"}]}
    assert _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "p1", "protocol": proto}).status_code == 200
    plan_id = _post(client, "/api/plan", csrf, {"pid": "P0001", "visit": 1, "name": "p1"}).json()["plan_id"]
    r = _post(client, "/api/run", csrf, {"tab": tab1, "pid": "P0001", "visit": 1, "plan_id": "sha256:older"})
    assert r.status_code == 409 and "older plan" in r.json()["error"] and r.json()["plan_id"] == plan_id
    assert not console.runner.active and not list((store.root / "P0001" / "visit-1").glob("run_log*"))


def test_bad_protocol_fields_are_named_and_nothing_is_saved(tmp_path):
    _, client = _client(tmp_path)
    store = ConsoleStore(tmp_path / "store")
    store.ensure()
    store.add_patient("P0001", "right", Rom(20, 40, 30, 15))
    csrf, _ = _page(client)
    base = {"kind": "dfpf", "df_deg": "10", "pf_deg": "10", "reps": "2", "max_speed_dps": "20"}
    for change, field, words in (({"df_deg": "25"}, "exercise[1].df_deg", "exceeds rom_deg.df = 20"),
                                 ({"df_deg": "ten"}, "exercise[1].df_deg", "expected a number, got 'ten'"),
                                 ({"reps": "2.5"}, "exercise[1].reps", "whole number"),
                                 ({"max_speed_dps": "900"}, "exercise[1].max_speed_dps", "not physical"),
                                 ({"kind": "jump"}, "exercise[1].kind", "unknown exercise kind")):
        proto = {"rest_s": "2", "exercise": [{**base, **change}]}
        r = _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "bad", "protocol": proto})
        assert r.status_code == 400 and r.json()["field"] == field and words in r.json()["error"], change
    assert not (store.root / "P0001" / "protocols").exists()


def test_patient_add_refuses_names_and_logs_only_the_code(tmp_path, caplog):
    _, client = _client(tmp_path)
    csrf, _ = _page(client)
    caplog.set_level(logging.INFO, logger="ankle_ocp.console")
    form = {"csrf": csrf, "side": "right", "df": "20", "pf": "40", "inv": "30", "ev": "15"}
    r = client.post("/patients", data={**form, "pid": "Jane Doe"}, headers={"Origin": ORIGIN})
    assert r.status_code == 400 and "never a name" in r.text
    r = client.post("/patients", data={**form, "pid": "P0042", "df": "abc"}, headers={"Origin": ORIGIN})
    assert r.status_code == 400 and "df: expected a number" in r.text
    r = client.post("/patients", data={**form, "pid": "P0042"}, headers={"Origin": ORIGIN}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/patients/P0042"
    assert "Jane" not in caplog.text and "P0042" in caplog.text
    assert client.get("/patients/P9999").status_code == 404
    r = client.get("/patients/..%2f..%2fetc")
    assert r.status_code in (400, 404) and "Traceback" not in r.text
