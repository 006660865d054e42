"""The clinic console: a Starlette (ASGI) app served by uvicorn, pages from Jinja2 templates, its
JavaScript (three.js, uPlot) vendored under ``static/vendor`` so that it works with no network.

One more front end: patients, visits, runs, files and protocols come from the patient record
(:mod:`ankle_ocp.app.record`); homing, the designed session, planning, the run and the report are
the pipeline's stages (:mod:`ankle_ocp.app.pipeline`) given the console's
:class:`~ankle_ocp.app.pipeline.Controls` (the stop, the live view's observer, progress); the
preview is the planner's own plan. Nothing here checks a plan or a pose itself.

Requests pass :class:`Guard` first: the ``Host`` header must name this server, every request gets a
session cookie, a server bound beyond loopback answers only sessions that logged in with the
start-up token, and a POST needs its session's CSRF token and this server's ``Origin``. Motion is
started only by POST; the WebSocket (``/ws``) checks the same Host, Origin and login before it is
accepted, streams the live view and carries the controlling page's heartbeat and the stop (a stop
is never refused, so it needs no CSRF token; nothing else comes that way).
"""
from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import datetime as dt
import json
import logging
import math
import shutil
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from jinja2 import Environment, FileSystemLoader, select_autoescape
from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from ankle_ocp.app import pipeline
from ankle_ocp.app.console.lease import Lease, LeaseRefused
from ankle_ocp.app.console.live import Fanout, Viewer
from ankle_ocp.app.console.motion import MotionBusy, MotionRunner, rig_problem
from ankle_ocp.app.console.preview import preview
from ankle_ocp.app.console.security import (COOKIE, CSRF_FIELD, CSRF_HEADER, Session, Sessions, host_allowed,
                                            host_names, origin_allowed, safe_file)
from ankle_ocp.app.console.workbench import Workbench
from ankle_ocp.app.pipeline import Outcome, RigSpec
from ankle_ocp.app.record import open_record
from ankle_ocp.app.record.api import Record, check_pid
from ankle_ocp.app.record.db import Unreachable
from ankle_ocp.app.record.progress import build_progress, course_figure
from ankle_ocp.app.record.store import sha256_file
from ankle_ocp.app.session_folder import FILES
from ankle_ocp.app.workflow import protocol_text
from ankle_ocp.errors import AnkleOcpError, BadInput, RecordingFailed
from ankle_ocp.formats.csvtext import number_cell
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from trajectories.protocol import KINDS, Protocol

HERE = Path(__file__).resolve().parent
log = logging.getLogger("ankle_ocp.console")
#: the designed session's defaults on the page (the command's: 60 s in all, the first 15 s population-safe)
SESSION_S, FIRST_S = pipeline.SessionRequest(out=".", rig=RigSpec()).duration_s, \
    pipeline.SessionRequest(out=".", rig=RigSpec()).first_s


@dataclass
class ConsoleConfig:
    host: str
    port: int
    rig: RigSpec                     #: the rig the console drives (its side is each patient's)
    work: Path                       #: the session folders of the visits being made (:mod:`.workbench`)
    token: str
    login_required: bool
    db: str | None = None            #: the record's URL (None: $ANKLE_OCP_DB, else SQLite in the state folder)
    db_store: str | None = None      #: the record's file store (None: the record's default)
    tls: bool = False                #: served over HTTPS: the session cookie is marked Secure


#: what a page offers after a run the record (or the pipeline's checks) refused before the rig opened
RUN_REFUSED = ("Nothing was moved. Plan again on this page: the plan is made inside the patient's current ROM in the "
               "record, from this visit's model (use the patient's latest model when the record has a newer one)")
RECORD_DOWN = "Nothing was moved: a run needs the patient record (check --db and the database server), then Run again"


class DatabaseDown(Exception):
    """The record cannot be reached now; the page says so in one line and tries again on reload."""


# ------------------------------------------------------------------------------------------------
# The console's state: one per server
# ------------------------------------------------------------------------------------------------
class Console:
    def __init__(self, config: ConsoleConfig):
        self.config = config
        self.work = Workbench(config.work, check_pid)
        self.sessions = Sessions(config.token, config.login_required)
        self.allowed_hosts = host_names(config.host, config.port)
        self.lease = Lease()
        self.fanout = Fanout()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.runner = MotionRunner(self.fanout, self.lease, self._changed)
        self.env = Environment(loader=FileSystemLoader(HERE / "templates"), autoescape=select_autoescape(["html"]))
        self._record: Record | None = None
        self._record_lock = threading.Lock()

    def set_port(self, port: int) -> None:
        """The port actually bound (``--bind HOST:0`` picks a free one)."""
        self.config.port = port
        self.allowed_hosts = host_names(self.config.host, port)

    # --- the record ---------------------------------------------------------------------------
    def record(self) -> Record:
        """The patient record, opened on first use (and again after it could not be reached)."""
        with self._record_lock:
            if self._record is None:
                try:
                    self._record = open_record(self.config.db, self.config.db_store)
                except (Unreachable, RecordingFailed) as exc:
                    raise DatabaseDown(str(exc)) from None
            return self._record

    def db_sync(self, fn, *args):
        """``fn(record, *args)``; the record's 'cannot be reached' as :class:`DatabaseDown`."""
        return _reaching_record(lambda: fn(self.record(), *args))

    async def db(self, fn, *args):
        """``fn(record, *args)`` in a worker thread: the event loop (the live view) never waits for the database."""
        return await asyncio.to_thread(self.db_sync, fn, *args)

    # --- state for the pages ------------------------------------------------------------------
    def state(self, session: Session | None = None, tab: str | None = None) -> dict:
        moving = self.runner.active
        h = self.lease.holder(moving=moving)
        m = self.runner.motion
        rig = self.config.rig
        return {"type": "state",
                "rig": {"backend": rig.backend, "simulated": rig.simulated, "rig_id": rig.id()},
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

    # --- the patient and the rig for a patient -----------------------------------------------
    def patient_ref(self, pid: str) -> pipeline.PatientRef:
        """The patient in the console's record, for the pipeline's stages (the record guards and registers)."""
        return pipeline.PatientRef(pid, pipeline.RecordRef(self.config.db, self.config.db_store))

    def rig_for(self, side: str, prompt) -> RigSpec:
        """The console's rig with the patient's foot; a simulated board (new at every connection)
        is homed in the motion's own connection, with the neutral confirmation asked on the page."""
        rig = self.config.rig
        return dataclasses.replace(rig, side=side, home_first=prompt if rig.simulated else None)


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith("/api/")


def _error(console: Console, request: Request, status: int, message: str, **extra) -> Response:
    if _wants_json(request) or request.scope.get("type") == "websocket":
        return JSONResponse({"error": message, **extra}, status)
    html = console.env.get_template("error.html").render(message=message, status=status, csrf="", tab="",
                                                         rig=console.config.rig, login_required=False,
                                                         database=extra.get("database", False))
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
                secure = self.console.config.tls
                message["headers"] = list(message["headers"]) + [(b"set-cookie", _cookie(cookie, secure))]
            await send(message)
        await self.app(scope, receive, with_cookie)

    async def _send(self, scope, receive, send, response: Response, cookie):
        if cookie is not None:
            response.raw_headers.append((b"set-cookie", _cookie(cookie, self.console.config.tls)))
        await response(scope, receive, send)

    async def _refuse(self, scope, receive, send, status: int, message: str, cookie=None):
        log.info("refused %s %s: %s", scope.get("method", "WS"), scope["path"], message)
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 4000 + status})
            return
        request = Request(scope, receive)
        await self._send(scope, receive, send, _error(self.console, request, status, message), cookie)


def _cookie(sid: str, secure: bool) -> bytes:
    return f"{COOKIE}={sid}; Path=/; HttpOnly; SameSite=Strict{'; Secure' if secure else ''}".encode()


# ------------------------------------------------------------------------------------------------
# Reading the request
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


def _number(v, where: str, whole: bool = False, file: str | None = "protocol"):
    """A form field as a number (the formats' own cell check), or BadInput naming the field."""
    text = str(v).strip()
    x = number_cell(text, file, where)
    if whole:
        if not x.is_integer():
            raise BadInput(f"expected a whole number, got {text}", file=file, where=where)
        return int(x)
    return x


def _rom_from(data: dict) -> Rom:
    vals = []
    for k in ("df", "pf", "inv", "ev"):
        v = _number(data.get(k, ""), k, file=None)
        if v <= 0 or v > 90:
            raise BadInput(f"expected a measured range of 0 to 90 degrees, got {v:g}", where=k)
        vals.append(v)
    return Rom(*vals)


def _visit_number(data: dict) -> int:
    try:
        n = int(data.get("visit", 0))
    except (TypeError, ValueError):
        raise BadInput(f"expected a visit number, got {data.get('visit')!r}", where="visit") from None
    if n < 1:
        raise BadInput(f"expected a visit number, got {n}", where="visit")
    return n


def _protocol_of(data: dict, rom: Rom) -> Protocol:
    """The page's protocol (strings from the form) as a Protocol with the patient's ROM in the
    record, or BadInput naming the field (the protocol's own checks)."""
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


# ------------------------------------------------------------------------------------------------
# What a visit page shows (from the record and the visit's folder)
# ------------------------------------------------------------------------------------------------
def _model_view(path: Path | None) -> dict | None:
    if path is None or not path.is_file():
        return None
    try:
        m = PatientModel.load(path)
    except AnkleOcpError as exc:
        return {"error": str(exc)}
    return {"ttj": [round(float(x), 5) for x in m.ttj_axis_rig()], "stj": [round(float(x), 5) for x in m.stj_axis_rig()],
            "signs": list(m.clinical_signs()), "side": m.side,
            "angles": [round(x, 2) for x in (m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg)],
            "ci95": [None if x is None or not math.isfinite(x) else round(x, 2) for x in (m.ttj_ci95_deg, m.stj_ci95_deg)]}


def _plan_id(folder: Path | None) -> str | None:
    sp = folder / FILES["plan_summary"] if folder is not None else None
    if sp is None or not sp.is_file():
        return None
    try:
        return json.loads(sp.read_text()).get("plan_samples_hash")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None


def _visit_context(c: Console, rec: Record, pid: str, n: int) -> dict:
    """Everything the visit page shows (runs in the worker thread: the record is queried here)."""
    patient = rec.patient(pid)
    row = next((v for v in rec.visits(pid) if v.number == n), None)
    folder = c.work.folder(pid, n)
    if row is None and folder is None:
        raise HTTPException(404, f"patient {pid} has no visit {n}")
    files = rec.visit_files(pid, n) if row is not None else {}
    runs = rec.visit_runs(pid, n) if row is not None else []
    model_path = (folder / FILES["model"]) if folder is not None and (folder / FILES["model"]).is_file() else (
        rec.file_path(files[FILES["model"]]) if FILES["model"] in files else None)
    recorded = set(files.values()) | {r.log_sha256 for r in runs}     # a later run is a version of run_log.csv
    unrecorded = [p.name for p in c.work.run_logs(folder)] if folder is not None else []
    unrecorded = [name for name in unrecorded if sha256_file(folder / name) not in recorded]
    session_files = [f for f in ("pattern_first.csv", "session_first.csv", "model_first.json", "pattern_second.csv",
                                 "session_second.csv", FILES["model"]) if folder is not None and (folder / f).is_file()]
    latest = rec.latest_model(pid)
    rom = patient.rom
    return {"patient": patient, "visit": n, "row": row, "folder": folder is not None, "files": files, "runs": runs,
            "unrecorded_logs": unrecorded, "model": _model_view(model_path), "plan_id": _plan_id(folder),
            "protocols": [p.name for p in rec.protocols(pid)], "kinds": KINDS,
            "latest_model": latest if latest is not None and latest.visit != n else None,
            "session_started": bool(session_files) and FILES["model"] not in session_files,
            "session_s": SESSION_S, "first_s": FIRST_S,
            "rom": None if rom is None else {"df": rom.df, "pf": rom.pf, "inv": rom.inv, "ev": rom.ev}}


def _recorded(c: Console, pid: str, n: int, recorded: pipeline.Recorded | None) -> dict:
    """What a stage's registration in the record did (the pipeline's ``recorded``), for the page in one
    line: ``registered`` when it did, ``advice`` (why not; the files stay in the visit's folder) when
    it did not. A new visit the record numbered otherwise renames the console's folder to its number."""
    if recorded is None:
        return {}
    if not recorded.ok:
        return {"advice": recorded.line()}
    reg = recorded.registration
    if reg.new_visit and reg.visit != n and c.work.folder(pid, n) is not None:
        try:                                # a command registered another visit meanwhile: the record's number
            c.work.renumber(pid, n, reg.visit)
        except BadInput as exc:             # registered all the same: the folder keeps its number here
            return {"registered": recorded.line(), "advice": f"{recorded.line()}; {exc}"}
    return {"registered": recorded.line()}


def _reaching_record(fn, *args):
    """``fn(*args)`` (a pipeline stage); the record's 'cannot be reached' as :class:`DatabaseDown`."""
    try:
        return fn(*args)
    except (Unreachable, RecordingFailed) as exc:
        raise DatabaseDown(str(exc)) from None


# ------------------------------------------------------------------------------------------------
# The app
# ------------------------------------------------------------------------------------------------
def build_app(console: Console) -> Starlette:
    c = console

    async def patient_or_404(pid: str):
        try:
            return await c.db(lambda rec: rec.patient(check_pid(pid, where="patient id")))
        except BadInput as exc:
            raise HTTPException(404, str(exc)) from None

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
        q = request.query_params.get("q", "").strip()
        rows = await c.db(lambda rec: rec.patients(q or None))
        return c.render("patients.html", request, patients=rows, q=q, error=None, form={})

    async def add_patient(request: Request):
        data = await _form(request)
        try:
            rom = _rom_from(data)
            p = await c.db(lambda rec: rec.add_patient(str(data.get("pid", "")).strip(), data.get("side", ""), rom=rom))
        except BadInput as exc:
            rows = await c.db(lambda rec: rec.patients())
            return c.render("patients.html", request, 400, patients=rows, q="", error=str(exc), form=data)
        log.info("patient %s added", p.pid)
        return RedirectResponse(f"/patients/{p.pid}", 303)

    async def patient(request: Request):
        p = await patient_or_404(request.path_params["pid"])

        def read(rec):
            visits = rec.visits(p.pid)
            recorded = {v.number for v in visits}
            open_ = [n for n in c.work.numbers(p.pid) if n not in recorded]
            return visits, open_, rec.protocols(p.pid)
        visits, open_, protocols = await c.db(read)
        figure = None
        if visits:                           # the record's progress figure (the progress page's own)
            svg = await asyncio.to_thread(course_figure, visits)
            figure = base64.b64encode(svg).decode("ascii")
        return c.render("patient.html", request, patient=p, visits=visits, open_visits=open_, protocols=protocols,
                        figure=figure)

    async def progress_page(request: Request):
        p = await patient_or_404(request.path_params["pid"])
        visits = await c.db(lambda rec: rec.visits(p.pid))
        shown = await c.db(lambda rec: rec.loc.shown)
        return HTMLResponse(await asyncio.to_thread(build_progress, p, visits, shown))

    async def new_visit(request: Request):
        p = await patient_or_404(request.path_params["pid"])
        await _form(request)
        recorded = [v.number for v in await c.db(lambda rec: rec.visits(p.pid))]
        n = c.work.new(p.pid, recorded)
        log.info("visit %d of %s opened", n, p.pid)
        return RedirectResponse(f"/patients/{p.pid}/visits/{n}", 303)

    async def visit(request: Request):
        p = await patient_or_404(request.path_params["pid"])
        ctx = await c.db(lambda rec: _visit_context(c, rec, p.pid, request.path_params["n"]))
        return c.render("visit.html", request, **ctx)

    async def use_latest_model(request: Request):
        p = await patient_or_404(request.path_params["pid"])
        n = request.path_params["n"]
        await _form(request)
        folder = c.work.folder(p.pid, n)
        if folder is None:
            raise BadInput(f"visit {n} is not open on this console", where="visit")
        if (folder / FILES["model"]).exists():
            raise BadInput("this visit has a model already", where="model")
        ref = await c.db(lambda rec: rec.latest_model(p.pid))
        if ref is None:
            raise BadInput(f"patient {p.pid} has no accepted model in the record yet: run the designed session",
                           where="model")
        src = await c.db(lambda rec: rec.model_path(ref))
        # today's visit is a visit of its own in the record (its plans, runs and dose are today's), its
        # model the one carried over, marked so (the axes were not identified again today)
        model = PatientModel.load(src)
        earlier = model.extra.get("carried_over")
        origin = earlier.get("from_visit", ref.visit) if isinstance(earlier, dict) else ref.visit   # where identified
        model.extra["carried_over"] = {"from_visit": origin, "at": dt.datetime.now().astimezone().isoformat()}
        model.save(folder / FILES["model"])
        try:
            reg = await c.db(lambda rec: rec.register_session_folder(p.pid, folder))
        except BaseException:
            (folder / FILES["model"]).unlink(missing_ok=True)    # nothing half done: the visit has no model yet
            raise
        _recorded(c, p.pid, n, pipeline.Recorded(reg))         # the record's number for it, if another was taken
        m = reg.visit if c.work.folder(p.pid, reg.visit) is not None else n
        log.info("visit %d of %s uses the model identified at visit %d", m, p.pid, origin)
        return RedirectResponse(f"/patients/{p.pid}/visits/{m}", 303)

    async def download(request: Request):
        """A file of a visit in the record, from the record's store (nowhere else)."""
        pid, n, name = request.path_params["pid"], request.path_params["n"], request.path_params["name"]
        try:
            check_pid(pid, where="patient id")
            files = await c.db(lambda rec: rec.visit_files(pid, n))
        except BadInput:
            raise HTTPException(404, "no such file in the record") from None
        sha = files.get(name)
        if sha is None:
            raise HTTPException(404, "no such file in the record")
        root = await c.db(lambda rec: rec.store.root)
        path = safe_file(root, f"{sha[:2]}/{sha[2:]}")
        media = {".csv": "text/csv", ".json": "application/json", ".toml": "text/plain"}.get(Path(name).suffix,
                                                                                            "application/octet-stream")
        return FileResponse(path, filename=name, media_type=media)

    async def visit_report(request: Request):
        """The session report of a visit, made from the record's files (``ankle-ocp report``)."""
        pid, n = request.path_params["pid"], request.path_params["n"]
        try:
            check_pid(pid, where="patient id")
            files = await c.db(lambda rec: rec.visit_files(pid, n))
        except BadInput:
            raise HTTPException(404, "no such visit in the record") from None
        if not files:
            raise HTTPException(404, "no such visit in the record")
        paths = await c.db(lambda rec: {name: rec.file_path(sha) for name, sha in files.items()})

        def make() -> str:
            with tempfile.TemporaryDirectory(prefix="ankle-ocp-report-") as tmp:
                for name, src in paths.items():
                    shutil.copyfile(src, Path(tmp) / name)
                res = pipeline.report(pipeline.ReportRequest(tmp))
                return res.path.read_text(encoding="utf-8")
        return HTMLResponse(await asyncio.to_thread(make))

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
            raise LeaseRefused("this page does not control the rig" +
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

    def _refuse_while_moving() -> None:
        if c.runner.active:
            raise LeaseRefused(f"the rig is busy: {c.runner.motion.what} is {c.runner.motion.state}")

    async def _open_visit(data: dict):
        pid = check_pid(str(data.get("pid", "")), where="patient id")
        n = _visit_number(data)
        p = await c.db(lambda rec: rec.patient(pid))
        folder = c.work.folder(pid, n)
        if folder is None:
            raise BadInput(f"visit {n} of {pid} is not open on this console (start a new visit on the patient's page)",
                           where="visit")
        return p, n, folder

    async def api_home(request: Request):
        data = await _json(request)
        _controller(request, data)
        jog = None
        if data.get("jog"):
            try:
                jog = tuple(float(x) for x in data["jog"])
            except (TypeError, ValueError):
                raise BadInput("expected two numbers of degrees (psi, theta)", where="jog") from None
        side = None
        if data.get("pid"):
            side = (await c.db(lambda rec: rec.patient(check_pid(str(data["pid"]), where="patient id")))).side
        rig = c.config.rig

        def work(controls, prompt):
            spec = dataclasses.replace(rig, side=side or rig.side)
            r = pipeline.home(pipeline.HomeRequest(spec, prompt, jog, forget=spec.simulated,
                                                   controls=pipeline.Controls(echo=controls.echo)))
            return {"outcome": Outcome.COMPLETED, "message": r.lines[-1] if r.lines else "homed", "lines": list(r.lines)}
        return _start("home", f"homing of rig {rig.id()}", work)

    async def api_check(request: Request):
        """Check the rig (reconnect): open it, read its firmware and faults, close it; nothing moves."""
        data = await _json(request)
        _controller(request, data)
        rig = c.config.rig

        def work(controls, prompt):
            r = rig.open()
            try:
                info = r.connect()
                faults = r.next_telemetry(timeout_s=1.0).fault_names
            finally:
                r.close()
            if faults:
                return {"outcome": Outcome.STOPPED, "rig_problem": "faulted",
                        "message": f"rig {rig.id()} answers (firmware {info.firmware_version}) with faults latched: "
                                   f"{', '.join(faults)}"}
            return {"outcome": Outcome.COMPLETED,
                    "message": f"rig {rig.id()} answers: firmware {info.firmware_version}, no fault latched"}
        return _start("check", f"check of rig {rig.id()}", work)

    async def api_session(request: Request):
        """The designed session (``ankle-ocp session``: stages while they pay, the joint fit) into the visit's folder."""
        data = await _json(request)
        _controller(request, data)
        _refuse_while_moving()
        p, n, folder = await _open_visit(data)
        if p.rom is None:
            raise BadInput(f"patient {p.pid} has no ROM in the record: enter the measured ROM first", where="rom")
        duration = _number(data.get("duration_s", SESSION_S), "duration_s", file=None)
        first = _number(data.get("first_s", FIRST_S), "first_s", file=None)
        resume = bool(data.get("resume"))

        def work(controls, prompt):
            req = pipeline.SessionRequest(folder, c.rig_for(p.side, prompt), p.rom, duration, first, resume=resume,
                                          controls=controls, patient=c.patient_ref(p.pid))
            res = pipeline.session(req)
            if res.outcome is not Outcome.COMPLETED:
                s = res.stop
                where = f"at stage {s.index} ({s.stage.title}); kept: {', '.join(s.kept)}"
                return {"outcome": res.outcome, "stage": s.stage.key, "detail": where,
                        "message": f"stopped {where}: {s.reason}; Continue the session resumes it"}
            said = _recorded(c, p.pid, n, res.recorded)
            return {"outcome": Outcome.COMPLETED, **said,
                    "message": f"session done: model.json identified; {res.recorded.line()}"}
        return _start("session", f"designed session of visit {n} of {p.pid}", work)

    async def api_preview(request: Request):
        data = await _json(request)
        p, n, folder = await _open_visit(data)
        if p.rom is None:
            raise BadInput(f"patient {p.pid} has no ROM in the record", where="rom")
        protocol = _protocol_of(data, p.rom)
        model = _model_of(folder)
        result = await asyncio.to_thread(preview, model, protocol, c.config.rig.limits())
        result["rom"] = {"df": p.rom.df, "pf": p.rom.pf, "inv": p.rom.inv, "ev": p.rom.ev}
        result["seq"] = data.get("seq")
        return JSONResponse(result)

    def _model_of(folder: Path) -> PatientModel:
        path = folder / FILES["model"]
        if not path.is_file():
            raise BadInput("this visit has no model yet: run the designed session first (or use the patient's latest "
                           "model)", where="model")
        return PatientModel.load(path)

    async def api_protocol_save(request: Request):
        data = await _json(request)
        pid = check_pid(str(data.get("pid", "")), where="patient id")
        p = await c.db(lambda rec: rec.patient(pid))
        if p.rom is None:
            raise BadInput(f"patient {pid} has no ROM in the record", where="rom")
        protocol = _protocol_of(data, p.rom)
        text = protocol_text(protocol, [f"Protocol of patient {pid}, made on the console; the ROM is the patient's "
                                        "ROM in the record."])
        name = str(data.get("name", ""))
        ref = await c.db(lambda rec: rec.save_protocol(pid, name, text))
        names = [r.name for r in await c.db(lambda rec: rec.protocols(pid))]
        log.info("protocol %s of %s saved (version %d)", ref.name, pid, ref.versions)
        return JSONResponse({"saved": ref.name, "versions": ref.versions, "protocols": names})

    async def api_plan(request: Request):
        data = await _json(request)
        _controller(request, data)
        _refuse_while_moving()
        p, n, folder = await _open_visit(data)
        name = str(data.get("name", ""))
        proto = await c.db(lambda rec: rec.protocol_path(p.pid, name))
        _model_of(folder)
        req = pipeline.PlanRequest(folder, out=str(folder) + "/", protocol=proto, rig_config=c.config.rig.config,
                                   force=True, patient=c.patient_ref(p.pid))
        res = await asyncio.to_thread(_reaching_record, pipeline.plan, req)
        log.info("visit %d of %s planned (%s)", n, p.pid, name)
        return JSONResponse({"plan_id": res.plan_hash, "duration_s": round(res.plan.duration, 2), "protocol": name,
                             "recorded": res.recorded.line(), "recorded_ok": res.recorded.ok})

    async def api_run(request: Request):
        data = await _json(request)
        _controller(request, data)
        p, n, folder = await _open_visit(data)
        plan_id = _plan_id(folder)
        if plan_id is None:
            raise BadInput("this visit has no plan yet: plan a saved protocol first", where="plan")
        if data.get("plan_id") != plan_id:
            return JSONResponse({"error": "this page shows an older plan than the visit's current one (planned again "
                                          "since, perhaps in another tab): nothing was started; the page now shows "
                                          "the current plan", "plan_id": plan_id, **c.state()}, 409)
        log_path = c.work.next_log(folder)

        def work(controls, prompt):
            # the record's guard (the plan is this patient's, for the latest accepted model, within the
            # record's current ROM) refuses before the rig is opened: the page shows why, nothing moved
            try:
                res = pipeline.run(pipeline.RunRequest(folder, c.rig_for(p.side, prompt), log_path, controls=controls,
                                                       patient=c.patient_ref(p.pid)))
            except BadInput as exc:
                if rig_problem(exc) is not None:
                    raise                                 # the rig's: named with what to do by the motion
                return {"outcome": Outcome.REFUSED, "message": str(exc), "plan_id": plan_id,
                        "advice": RECORD_DOWN if isinstance(exc, Unreachable) else RUN_REFUSED}
            out = {"outcome": res.outcome, "log": log_path.name, "plan_id": plan_id,
                   "message": res.message or (res.report.summary_lines()[0] if res.report else res.outcome.value),
                   "report": res.report.to_dict() if res.report is not None else None,
                   **_recorded(c, p.pid, n, res.recorded)}
            if res.report is not None and res.report.fault:
                out["rig_problem"] = "faulted"
            return out
        return _start("run", f"run of visit {n} of {p.pid} ({log_path.name})", work)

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
                elif msg == "stop":                     # the stop button, pressed (any page may stop)
                    c.runner.request_stop("button")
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
        c.work.ensure()
        with contextlib.suppress(DatabaseDown):      # the pages say so, and try again on each request
            await asyncio.to_thread(c.record)
        pump = asyncio.create_task(c.fanout.pump())
        try:
            yield
        finally:
            pump.cancel()
            c.runner.request_stop("server shutdown")
            await asyncio.to_thread(c.runner.join, 30.0)
            if c._record is not None:
                c._record.close()

    # --- errors: one line, never a stack trace in the browser ------------------------------------
    async def bad_input(request: Request, exc: BadInput):
        return _error(c, request, 400, str(exc), field=getattr(exc, "where", None))

    async def database_down(request: Request, exc: DatabaseDown):
        return _error(c, request, 503, f"the patient record cannot be reached: {exc}. Check --db and that the "
                                       "database server is running; reload the page to try again", database=True)

    async def refused(request: Request, exc: Exception):
        return _error(c, request, 403 if isinstance(exc, PermissionError) else 409, str(exc), **(
            c.state() if isinstance(exc, LeaseRefused) else {}))

    async def http_error(request: Request, exc: HTTPException):
        return _error(c, request, exc.status_code, exc.detail if exc.status_code != 404 or exc.detail != "Not Found"
                      else "no such patient, visit or page")

    async def failed(request: Request, exc: Exception):
        log.exception("internal error on %s", request.url.path)
        return _error(c, request, 500, f"the console failed ({exc.__class__.__name__}); the details are in the "
                                       "server's log")

    routes = [
        Route("/", index), Route("/login", login_page, methods=["GET"]), Route("/login", login_post, methods=["POST"]),
        Route("/patients", patients, methods=["GET"]), Route("/patients", add_patient, methods=["POST"]),
        Route("/patients/{pid}", patient), Route("/patients/{pid}/progress", progress_page),
        Route("/patients/{pid}/visits", new_visit, methods=["POST"]),
        Route("/patients/{pid}/visits/{n:int}", visit),
        Route("/patients/{pid}/visits/{n:int}/use-latest-model", use_latest_model, methods=["POST"]),
        Route("/files/{pid}/{n:int}/{name}", download), Route("/reports/{pid}/{n:int}", visit_report),
        Route("/api/state", api_state), Route("/api/lease", api_lease, methods=["POST"]),
        Route("/api/lease/release", api_release, methods=["POST"]), Route("/api/stop", api_stop, methods=["POST"]),
        Route("/api/answer", api_answer, methods=["POST"]), Route("/api/home", api_home, methods=["POST"]),
        Route("/api/check", api_check, methods=["POST"]), Route("/api/session", api_session, methods=["POST"]),
        Route("/api/preview", api_preview, methods=["POST"]), Route("/api/protocol", api_protocol_save, methods=["POST"]),
        Route("/api/plan", api_plan, methods=["POST"]), Route("/api/run", api_run, methods=["POST"]),
        WebSocketRoute("/ws", ws),
        Mount("/static", StaticFiles(directory=HERE / "static"), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={BadInput: bad_input, DatabaseDown: database_down, PermissionError: refused,
                                        LeaseRefused: refused, HTTPException: http_error, Exception: failed})
    return Guard(app, c)
