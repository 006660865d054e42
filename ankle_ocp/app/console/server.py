"""The clinic console: a Starlette (ASGI) app served by uvicorn, pages from Jinja2 templates, its
JavaScript (three.js, uPlot) vendored under ``static/vendor`` so that it works with no network.

Requests pass :class:`Guard` first: the ``Host`` header must name this server, every request gets a
session cookie, a server bound beyond loopback answers only sessions that logged in with the
start-up token, and a POST needs its session's CSRF token and this server's ``Origin``. Motion is
started only by POST; the WebSocket (``/ws``) checks the same Host, Origin and login before it is
accepted, streams the live view and carries the controlling page's heartbeat.
"""
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

from jinja2 import Environment, FileSystemLoader, select_autoescape
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from ankle_ocp.app.console import adapter
from ankle_ocp.app.console.adapter import RigSpec
from ankle_ocp.app.console.lease import Lease, LeaseRefused
from ankle_ocp.app.console.live import Fanout, Viewer
from ankle_ocp.app.console.motion import MotionBusy, MotionRunner
from ankle_ocp.app.console.security import (COOKIE, CSRF_FIELD, CSRF_HEADER, Session, Sessions, host_allowed,
                                            host_names, origin_allowed, safe_file)
from ankle_ocp.app.console.store import ConsoleStore, check_pid
from ankle_ocp.errors import AnkleOcpError, BadInput
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.stream import OperatorStop
from trajectories.protocol import KINDS, Protocol

HERE = Path(__file__).resolve().parent
log = logging.getLogger("ankle_ocp.console")


@dataclass
class ConsoleConfig:
    host: str
    port: int
    rig: RigSpec
    store: Path
    token: str
    login_required: bool
    db: str | None = None


# ------------------------------------------------------------------------------------------------
# The console's state: one per server
# ------------------------------------------------------------------------------------------------
class Console:
    def __init__(self, config: ConsoleConfig):
        self.config = config
        self.store = ConsoleStore(config.store)
        self.sessions = Sessions(config.token, config.login_required)
        self.allowed_hosts = host_names(config.host, config.port)
        self.lease = Lease()
        self.fanout = Fanout()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.runner = MotionRunner(self.fanout, self.lease, self._changed)
        self.env = Environment(loader=FileSystemLoader(HERE / "templates"), autoescape=select_autoescape(["html"]))

    def set_port(self, port: int) -> None:
        """The port actually bound (``--bind HOST:0`` picks a free one)."""
        self.config.port = port
        self.allowed_hosts = host_names(self.config.host, port)

    # --- state for the pages ------------------------------------------------------------------
    def state(self, session: Session | None = None, tab: str | None = None) -> dict:
        moving = self.runner.active
        h = self.lease.holder(moving=moving)
        m = self.runner.motion
        return {"type": "state",
                "rig": {"spec": self.config.rig.spec, "simulated": self.config.rig.simulated,
                        "rig_id": self.config.rig.rig_id},
                "lease": h.public() if h else None,
                "you_control": bool(h and session and (h.sid, h.tab) == (session.sid, tab)),
                "motion": m.public() if m else None,
                "viewers": len(self.fanout.viewers), "dropped_rows": self.fanout.dropped}

    def push_state(self) -> None:
        """The state to every page, each with whether it controls the rig (in the event loop's thread)."""
        for v in list(self.fanout.viewers):
            v.offer(self.state(v.session, v.tab))

    def _changed(self, motion) -> None:
        """From the worker thread: the motion's new state to every page."""
        loop = self.loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self.push_state)

    def render(self, name: str, request: Request, status: int = 200, **ctx) -> HTMLResponse:
        session: Session = request.scope["console_session"]
        tab = self.sessions.new_tab(session)
        html = self.env.get_template(name).render(csrf=session.csrf, tab=tab, rig=self.config.rig,
                                                  login_required=self.config.login_required, **ctx)
        return HTMLResponse(html, status)


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith("/api/")


def _error(console: Console, request: Request, status: int, message: str, **extra) -> Response:
    if _wants_json(request) or request.scope.get("type") == "websocket":
        return JSONResponse({"error": message, **extra}, status)
    html = console.env.get_template("error.html").render(message=message, status=status, csrf="", tab="",
                                                         rig=console.config.rig, login_required=False)
    return HTMLResponse(html, status)


# ------------------------------------------------------------------------------------------------
# The guard: Host, session cookie, login, CSRF and Origin (an ASGI middleware)
# ------------------------------------------------------------------------------------------------
class Guard:
    OPEN_PATHS = ("/login", "/static/")

    def __init__(self, app, console: Console):
        self.app = app
        self.console = console

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        c = self.console
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        if not host_allowed(headers.get("host"), c.allowed_hosts):
            return await self._refuse(scope, receive, send, 421, "this server does not answer to that host name")
        sid = None
        for part in headers.get("cookie", "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == COOKIE:
                sid = v
        session = c.sessions.get(sid)
        new_cookie = None
        if session is None:
            if scope["type"] == "websocket":
                return await self._refuse(scope, receive, send, 403, "no session")
            session = c.sessions.new()
            new_cookie = session.sid
        scope["console_session"] = session
        path = scope["path"]
        if c.config.login_required and not session.logged_in and not path.startswith(self.OPEN_PATHS):
            if scope["type"] == "http" and scope["method"] == "GET" and not path.startswith("/api/"):
                return await self._send(scope, receive, send, RedirectResponse("/login", 303), new_cookie)
            return await self._refuse(scope, receive, send, 401, "log in first (the token printed when the console started)",
                                      new_cookie)
        if scope["type"] == "websocket" and not origin_allowed(headers.get("origin"), c.allowed_hosts):
            return await self._refuse(scope, receive, send, 403, "cross-origin WebSocket refused")
        if scope["type"] == "http" and scope["method"] not in ("GET", "HEAD"):
            if not origin_allowed(headers.get("origin"), c.allowed_hosts):
                return await self._refuse(scope, receive, send, 403, "cross-origin request refused", new_cookie)
            if path != "/login":
                given = headers.get(CSRF_HEADER)
                if given is None:
                    scope["console_csrf_form"] = True     # checked by the form's handler
                elif not Sessions.csrf_ok(session, given):
                    return await self._refuse(scope, receive, send, 403, "missing or wrong CSRF token: reload the page",
                                              new_cookie)
        await self._send_app(scope, receive, send, new_cookie)

    async def _send_app(self, scope, receive, send, cookie):
        if cookie is None:
            return await self.app(scope, receive, send)

        async def with_cookie(message):
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + [(b"set-cookie", _cookie(cookie))]
            await send(message)
        await self.app(scope, receive, with_cookie)

    async def _send(self, scope, receive, send, response: Response, cookie):
        if cookie is not None:
            response.raw_headers.append((b"set-cookie", _cookie(cookie)))
        await response(scope, receive, send)

    async def _refuse(self, scope, receive, send, status: int, message: str, cookie=None):
        log.info("refused %s %s: %s", scope.get("method", "WS"), scope["path"], message)
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 4000 + status})
            return
        request = Request(scope, receive)
        await self._send(scope, receive, send, _error(self.console, request, status, message), cookie)


def _cookie(sid: str) -> bytes:
    return f"{COOKIE}={sid}; Path=/; HttpOnly; SameSite=Strict".encode()


# ------------------------------------------------------------------------------------------------
# Pages
# ------------------------------------------------------------------------------------------------
def _session(request: Request) -> Session:
    return request.scope["console_session"]


async def _form(request: Request) -> dict:
    form = await request.form()
    data = {k: str(v) for k, v in form.items()}
    if request.scope.get("console_csrf_form") and not Sessions.csrf_ok(_session(request), data.get(CSRF_FIELD)):
        raise PermissionError("missing or wrong CSRF token: reload the page")
    return data


async def _json(request: Request) -> dict:
    if request.scope.get("console_csrf_form"):
        raise PermissionError("missing or wrong CSRF token: reload the page")
    try:
        data = json.loads(await request.body() or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise BadInput("expected a JSON object", where="request") from None
    if not isinstance(data, dict):
        raise BadInput("expected a JSON object", where="request")
    return data


def _rom_from(data: dict) -> Rom:
    vals = []
    for k in ("df", "pf", "inv", "ev"):
        text = data.get(k, "").strip()
        try:
            v = float(text)
        except ValueError:
            raise BadInput(f"expected a number of degrees, got {text!r}", where=k) from None
        if not math.isfinite(v) or v <= 0 or v > 90:
            raise BadInput(f"expected a measured range of 0 to 90 degrees, got {text}", where=k)
        vals.append(v)
    return Rom(*vals)


def _visit_context(c: Console, pid: str, n: int) -> dict:
    p = c.store.patient(pid)
    folder = c.store.visit_dir(pid, n)
    model = None
    if (folder / "model.json").is_file():
        try:
            m = PatientModel.load(folder / "model.json")
            model = {"ttj": [round(float(x), 5) for x in m.ttj_axis_rig()], "stj": [round(float(x), 5) for x in m.stj_axis_rig()],
                     "signs": list(m.clinical_signs()), "side": m.side}
        except AnkleOcpError as exc:
            model = {"error": str(exc)}
    plan_id = None
    sp = folder / "plan.summary.json"
    if sp.is_file():
        try:
            plan_id = json.loads(sp.read_text()).get("plan_samples_hash")
        except (json.JSONDecodeError, UnicodeDecodeError):
            plan_id = None
    earlier = [v for v in c.store.visits(pid) if v < n and (c.store.visit_dir(pid, v) / "model.json").is_file()]
    return {"patient": p, "visit": n, "files": c.store.files(pid, n), "runs": c.store.runs(pid, n),
            "model": model, "plan_id": plan_id, "protocols": c.store.protocols(pid), "kinds": KINDS,
            "earlier_model": earlier[-1] if earlier else None,
            "rom": {"df": p.rom.df, "pf": p.rom.pf, "inv": p.rom.inv, "ev": p.rom.ev}}


def build_app(console: Console) -> Starlette:
    c = console

    async def index(request: Request):
        return RedirectResponse("/patients", 303)

    async def login_page(request: Request):
        session = _session(request)
        token = request.query_params.get("token")
        if token is not None and c.sessions.login(session, token):
            return RedirectResponse("/patients", 303)
        if not c.config.login_required or session.logged_in:
            return RedirectResponse("/patients", 303)
        return c.render("login.html", request, 401 if token is not None else 200,
                        error="wrong token" if token is not None else None)

    async def login_post(request: Request):
        session = _session(request)
        form = await request.form()
        if c.sessions.login(session, str(form.get("token", ""))):
            return RedirectResponse("/patients", 303)
        return c.render("login.html", request, 401, error="wrong token")

    async def patients(request: Request):
        q = request.query_params.get("q", "")
        return c.render("patients.html", request, patients=c.store.patients(q), q=q, error=None, form={})

    async def add_patient(request: Request):
        data = await _form(request)
        try:
            rom = _rom_from(data)
            p = c.store.add_patient(data.get("pid", ""), data.get("side", ""), rom)
        except BadInput as exc:
            return c.render("patients.html", request, 400, patients=c.store.patients(), q="", error=str(exc),
                            form=data)
        log.info("patient %s added", p.pid)
        return RedirectResponse(f"/patients/{p.pid}", 303)

    async def patient(request: Request):
        pid = request.path_params["pid"]
        p = c.store.patient(pid)
        visits = [{"n": n, "runs": c.store.runs(pid, n),
                   "model": (c.store.visit_dir(pid, n) / "model.json").is_file()} for n in c.store.visits(pid)]
        return c.render("patient.html", request, patient=p, visits=visits, protocols=c.store.protocols(pid))

    async def new_visit(request: Request):
        pid = request.path_params["pid"]
        await _form(request)
        n = c.store.new_visit(pid)
        return RedirectResponse(f"/patients/{pid}/visits/{n}", 303)

    async def visit(request: Request):
        pid, n = request.path_params["pid"], request.path_params["n"]
        return c.render("visit.html", request, **_visit_context(c, pid, n))

    async def reuse_model(request: Request):
        pid, n = request.path_params["pid"], request.path_params["n"]
        await _form(request)
        ctx = _visit_context(c, pid, n)
        if ctx["earlier_model"] is None:
            raise BadInput("no earlier visit of this patient has a model", where="model")
        src = c.store.visit_dir(pid, ctx["earlier_model"]) / "model.json"
        (c.store.visit_dir(pid, n) / "model.json").write_bytes(src.read_bytes())
        return RedirectResponse(f"/patients/{pid}/visits/{n}", 303)

    async def download(request: Request):
        path = safe_file(c.store.root, request.path_params["path"])
        return FileResponse(path, filename=path.name)

    # --- the API ------------------------------------------------------------------------------
    def _tab(request: Request, data: dict) -> str:
        tab = str(data.get("tab", ""))
        if tab not in _session(request).tabs:
            raise PermissionError("this page is not known to the console: reload it")
        return tab

    def _controller(request: Request, data: dict) -> str:
        tab = _tab(request, data)
        s = _session(request)
        if not c.lease.holds(s.sid, tab, moving=c.runner.active):
            h = c.lease.holder(moving=c.runner.active)
            raise LeaseRefused(f"this page does not control the rig" +
                               (f": {h.who} does since {h.since:%H:%M:%S}" if h else ": take control first"))
        return tab

    async def api_state(request: Request):
        return JSONResponse(c.state(_session(request), request.query_params.get("tab")))

    async def api_lease(request: Request):
        data = await _json(request)
        tab = _tab(request, data)
        s = _session(request)
        client = request.client.host if request.client else "?"
        c.lease.take(s.sid, tab, f"page {tab[:4]} ({client})", moving=c.runner.active)
        c.push_state()
        return JSONResponse(c.state(s, tab))

    async def api_release(request: Request):
        data = await _json(request)
        tab = _tab(request, data)
        if c.runner.active:
            raise LeaseRefused("the rig is moving: stop it first, then release control")
        c.lease.release(_session(request).sid, tab)
        c.push_state()
        return JSONResponse(c.state(_session(request), tab))

    async def api_stop(request: Request):
        """The stop button: any page of a logged-in session may stop (stopping is never refused)."""
        data = await _json(request)
        stopped = c.runner.request_stop("button")
        return JSONResponse({"stopping": stopped, "clicked_at": data.get("clicked_at"), **c.state(_session(request))})

    async def api_answer(request: Request):
        data = await _json(request)
        _controller(request, data)
        return JSONResponse({"answered": c.runner.answer(bool(data.get("yes")))})

    def _start(kind: str, what: str, work) -> JSONResponse:
        try:
            m = c.runner.start(kind, what, work)
        except MotionBusy as exc:
            return JSONResponse({"error": f"the rig is busy: {exc}", **c.state()}, 409)
        log.info("%s started: %s", kind, what)
        return JSONResponse({"motion": m.public()})

    async def api_home(request: Request):
        data = await _json(request)
        _controller(request, data)
        jog = None
        if data.get("jog"):
            try:
                jog = tuple(float(x) for x in data["jog"])
            except (TypeError, ValueError):
                raise BadInput("expected two numbers of degrees (psi, theta)", where="jog") from None

        rig = c.config.rig
        if data.get("pid"):
            rig = dataclasses.replace(rig, side=c.store.patient(check_pid(data["pid"])).side)

        def work(controls, prompt):
            r = adapter.home_rig(rig, prompt, jog=jog)
            return {"message": r.lines[-1] if r.lines else "homed", "lines": list(r.lines)}
        return _start("home", f"homing of rig {c.config.rig.rig_id}", work)

    def _protocol_of(data: dict, rom: Rom) -> Protocol:
        """The page's protocol (strings from the form) as a Protocol with the patient's ROM, or BadInput naming the field."""
        spec = data.get("protocol")
        if not isinstance(spec, dict):
            raise BadInput("expected the protocol's fields", where="protocol")
        d: dict = {"rom_deg": {"df": rom.df, "pf": rom.pf, "inv": rom.inv, "ev": rom.ev}}
        if str(spec.get("rest_s", "")).strip():
            d["rest_s"] = _number(spec["rest_s"], "rest_s")
        exs = spec.get("exercise")
        if not isinstance(exs, list):
            raise BadInput("expected a list of exercises", where="exercise")
        d["exercise"] = []
        for i, e in enumerate(exs, start=1):
            if not isinstance(e, dict):
                raise BadInput("expected an exercise's fields", where=f"exercise[{i}]")
            out = {}
            for k, v in e.items():
                if k == "kind":
                    out[k] = str(v)
                elif str(v).strip():
                    out[k] = _number(v, f"exercise[{i}].{k}", whole=(k == "reps"))
            d["exercise"].append(out)
        return Protocol.from_dict(d, source="protocol")

    def _model(pid: str, n: int) -> tuple[PatientModel, Path]:
        path = c.store.visit_dir(pid, n) / "model.json"
        if not path.is_file():
            raise BadInput("this visit has no model yet: run the designed session first (or use an earlier "
                           "visit's model)", where="model")
        return PatientModel.load(path), path

    async def api_preview(request: Request):
        data = await _json(request)
        pid, n = check_pid(data.get("pid", "")), int(data.get("visit", 0))
        p = c.store.patient(pid)
        protocol = _protocol_of(data, p.rom)
        model, _ = _model(pid, n)
        result = await asyncio.to_thread(adapter.preview, model, protocol)
        result["rom"] = {"df": p.rom.df, "pf": p.rom.pf, "inv": p.rom.inv, "ev": p.rom.ev}
        result["seq"] = data.get("seq")
        return JSONResponse(result)

    async def api_protocol_save(request: Request):
        data = await _json(request)
        pid = check_pid(data.get("pid", ""))
        p = c.store.patient(pid)
        protocol = _protocol_of(data, p.rom)
        path = c.store.protocol_path(pid, data.get("name", ""))
        adapter.save_protocol(protocol, path, [f"Protocol of patient {pid}, made on the console; the ROM is the "
                                               "patient's recorded ROM."])
        return JSONResponse({"saved": path.stem, "protocols": c.store.protocols(pid)})

    async def api_plan(request: Request):
        data = await _json(request)
        pid, n = check_pid(data.get("pid", "")), int(data.get("visit", 0))
        c.store.patient(pid)
        if c.runner.active:
            return JSONResponse({"error": "the rig is moving: the plan cannot be changed now", **c.state()}, 409)
        _, model_path = _model(pid, n)
        proto = c.store.protocol_path(pid, data.get("name", ""))
        if not proto.is_file():
            raise BadInput(f"no saved protocol {data.get('name')!r}", where="protocol name")
        plan = await asyncio.to_thread(adapter.plan_visit, model_path, proto, c.store.visit_dir(pid, n))
        return JSONResponse({"plan_id": plan.summary["plan_samples_hash"], "duration_s": round(plan.duration, 2),
                             "files": c.store.files(pid, n)})

    async def api_run(request: Request):
        data = await _json(request)
        _controller(request, data)
        pid, n = check_pid(data.get("pid", "")), int(data.get("visit", 0))
        ctx = _visit_context(c, pid, n)
        if ctx["plan_id"] is None:
            raise BadInput("this visit has no plan yet: plan a saved protocol first", where="plan")
        if data.get("plan_id") != ctx["plan_id"]:
            return JSONResponse({"error": "this page shows an older plan than the visit's current one (planned again "
                                          "since, perhaps in another tab): nothing was started; reload the page",
                                 "plan_id": ctx["plan_id"], **c.state()}, 409)
        folder = c.store.visit_dir(pid, n)
        log_path = c.store.next_log(pid, n)
        plan_id = ctx["plan_id"]
        rig = dataclasses.replace(c.config.rig, side=ctx["patient"].side)

        def work(controls, prompt):
            entry = {"log": log_path.name, "plan_id": plan_id, "started": c.runner.motion.started}
            try:
                report = adapter.run_visit(rig, folder / "plan.csv", folder / "model.json", log_path,
                                           controls=controls, confirm=prompt)
            except OperatorStop as exc:
                m = c.runner.motion
                partial = getattr(exc, "partial", None)
                entry.update(outcome="stopped", stop_source=m.stop_source,
                             stop_reason="dead-man" if m.stop_source == "dead-man" else "stopped by operator",
                             n_streamed=getattr(partial, "n_streamed", None))
                raise
            except AnkleOcpError as exc:
                rep = getattr(exc, "report", None)
                entry.update(outcome="stopped" if rep is not None else "refused", stop_reason=str(exc),
                             n_streamed=getattr(rep, "n_streamed", None))
                raise
            except BaseException:
                entry.setdefault("outcome", "failed")
                raise
            else:
                entry.update(outcome="completed", stop_reason=None, n_streamed=report.n_streamed)
            finally:
                if log_path.exists() or entry.get("outcome") != "failed":
                    c.store.add_run(pid, n, entry)
            return {"message": report.summary_lines()[0], "report": report.to_dict()}
        return _start("run", f"run of visit {n} of {pid} ({log_path.name})", work)

    # --- the WebSocket: live view and heartbeat -------------------------------------------------
    async def ws(websocket: WebSocket):
        session: Session = websocket.scope["console_session"]
        tab = websocket.query_params.get("tab", "")
        if tab not in session.tabs:
            await websocket.close(code=4403)
            return
        await websocket.accept()
        heartbeat_only = websocket.query_params.get("role") == "heartbeat"
        viewer = None
        sender = None
        if not heartbeat_only:
            viewer = Viewer(session=session, tab=tab)
            c.fanout.viewers.add(viewer)
            viewer.offer(c.state(session, tab))

            async def send_loop():
                while True:
                    msg = await viewer.queue.get()
                    await websocket.send_text(json.dumps(msg, allow_nan=False))
            sender = asyncio.create_task(send_loop())
        try:
            while True:
                msg = await websocket.receive_text()
                if msg == "hb":
                    c.lease.beat(session.sid, tab)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            if viewer is not None:
                c.fanout.viewers.discard(viewer)
            if sender is not None:
                sender.cancel()

    @contextlib.asynccontextmanager
    async def lifespan(app):
        c.loop = asyncio.get_running_loop()
        c.store.ensure()
        pump = asyncio.create_task(c.fanout.pump())
        try:
            yield
        finally:
            pump.cancel()
            c.runner.request_stop("server shutdown")
            await asyncio.to_thread(c.runner.join, 30.0)

    # --- errors: one line, never a stack trace in the browser ------------------------------------
    async def bad_input(request: Request, exc: BadInput):
        return _error(c, request, 400, str(exc), field=getattr(exc, "where", None))

    async def refused(request: Request, exc: Exception):
        return _error(c, request, 403 if isinstance(exc, PermissionError) else 409, str(exc), **(
            c.state() if isinstance(exc, LeaseRefused) else {}))

    async def not_found(request: Request, exc: Exception):
        return _error(c, request, 404, "no such patient, visit or page")

    async def failed(request: Request, exc: Exception):
        log.exception("internal error on %s", request.url.path)
        return _error(c, request, 500, _failure_line(exc))

    routes = [
        Route("/", index), Route("/login", login_page, methods=["GET"]), Route("/login", login_post, methods=["POST"]),
        Route("/patients", patients, methods=["GET"]), Route("/patients", add_patient, methods=["POST"]),
        Route("/patients/{pid}", patient), Route("/patients/{pid}/visits", new_visit, methods=["POST"]),
        Route("/patients/{pid}/visits/{n:int}", visit),
        Route("/patients/{pid}/visits/{n:int}/reuse-model", reuse_model, methods=["POST"]),
        Route("/files/{path:path}", download),
        Route("/api/state", api_state), Route("/api/lease", api_lease, methods=["POST"]),
        Route("/api/lease/release", api_release, methods=["POST"]), Route("/api/stop", api_stop, methods=["POST"]),
        Route("/api/answer", api_answer, methods=["POST"]), Route("/api/home", api_home, methods=["POST"]),
        Route("/api/preview", api_preview, methods=["POST"]), Route("/api/protocol", api_protocol_save, methods=["POST"]),
        Route("/api/plan", api_plan, methods=["POST"]), Route("/api/run", api_run, methods=["POST"]),
        WebSocketRoute("/ws", ws),
        Mount("/static", StaticFiles(directory=HERE / "static"), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={BadInput: bad_input, PermissionError: refused, LeaseRefused: refused,
                                        KeyError: not_found, 404: not_found, Exception: failed})
    return Guard(app, c)


def _number(v, where: str, whole: bool = False):
    text = str(v).strip()
    try:
        x = float(text)
    except ValueError:
        raise BadInput(f"expected a number, got {text!r}", file="protocol", where=where) from None
    if whole:
        if not x.is_integer():
            raise BadInput(f"expected a whole number, got {text}", file="protocol", where=where)
        return int(x)
    return x


def _failure_line(exc: Exception) -> str:
    """What the page says about an error it did not expect: one line, no trace."""
    name = type(exc).__module__ or ""
    if name.startswith("sqlalchemy"):
        return "the patient database cannot be reached; check --db and that the database server is running"
    return f"the console failed ({exc.__class__.__name__}); the details are in the server's log"
