"""``ankle-ocp serve [--db URL] [--rig sim|emulator|PORT] [--bind 127.0.0.1:8765]``: the clinic console.

The patients, their visits, runs, files and progress come from the patient record (--db, as the
record's commands); the visits being made keep their session folders in --work until the record
has them. Binds loopback by default (no login: only this computer reaches it). Any other address
needs the login token printed at start (as notebook servers do); every request without it is refused.
Beyond loopback the console is served over HTTPS (--tls-cert, --tls-key: the certificate must name
the --bind address), so the token and the patients' pages never cross the network in clear; plain
HTTP there only with --insecure-http.
"""
from __future__ import annotations

import argparse
import ipaddress
import logging
import socket
import sys
from pathlib import Path

from ankle_ocp.app.cliutil import add_db_option, parse_axes
from ankle_ocp.app.console.security import DEFAULT_BIND, is_loopback, new_token, parse_bind
from ankle_ocp.app.pipeline import RigSpec
from ankle_ocp.errors import BadInput
from ankle_ocp.state import STATE_DIR_ENV, state_dir

#: the visits' session folders, in the state folder unless --work says otherwise
WORK_NAME = "console"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the clinic console in the browser: patients, the live foot, a stop on screen",
                       description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", default="sim", metavar="sim|emulator|SERIAL_PORT",
                   help="sim: the digital twin in real time (default); emulator: the real firmware on an emulated "
                        "ATmega2560; otherwise a serial port (e.g. /dev/ttyACM0)")
    p.add_argument("--bind", default=DEFAULT_BIND, metavar="HOST:PORT",
                   help=f"where to listen (default {DEFAULT_BIND}: this computer only; another address needs the "
                        "login token printed at start; port 0 picks a free one)")
    add_db_option(p)
    p.add_argument("--work", default=None, metavar="DIR",
                   help=f"the session folders of the visits being made (default: {WORK_NAME}/ in the state folder)")
    p.add_argument("--state-dir", default=None, metavar="DIR",
                   help=f"the host's rig state (confirmed zero, last pose), shared with run/acquire/home "
                        f"(default ${STATE_DIR_ENV}, else $XDG_STATE_HOME/ankle-ocp)")
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, docs/formats.md#rig-toml)")
    p.add_argument("--sim-axes", default=None, metavar="TZ,TY,PZ,PY",
                   help="sim/emulator: the hidden patient's anatomical axes (deg; default 10,79,42,22)")
    p.add_argument("--tls-cert", default=None, metavar="CERT.pem",
                   help="serve HTTPS with this certificate (PEM; it must name the --bind address); with --tls-key")
    p.add_argument("--tls-key", default=None, metavar="KEY.pem", help="the certificate's private key (PEM)")
    p.add_argument("--insecure-http", action="store_true",
                   help="beyond loopback, serve plain HTTP anyway (the token and the pages travel in clear: only on "
                        "a network no one else can reach)")
    p.set_defaults(func=serve_cmd)


def tls_files(cert: str | None, key: str | None) -> tuple[str, str] | None:
    """(cert, key) that load as a certificate and its key, None for neither; one line naming the file."""
    import ssl  # local import: needed only to check the files
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise BadInput("give both the certificate and its key", where="--tls-key" if cert else "--tls-cert")
    for path, option in ((cert, "--tls-cert"), (key, "--tls-key")):
        if not Path(path).is_file():
            raise BadInput(f"{path}: no such file", where=option)
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert, key)
    except (ssl.SSLError, OSError, ValueError) as exc:
        raise BadInput(f"{cert} with {key}: not a PEM certificate and its private key ({exc})",
                       where="--tls-cert") from None
    return cert, key


def serve_cmd(args: argparse.Namespace) -> int:
    host, port = parse_bind(args.bind)
    if ipaddress.ip_address(host if host != "localhost" else "127.0.0.1").is_unspecified:
        raise BadInput(f"{host} is every address at once, and the console answers only requests that name the one it "
                       "listens on: bind the address the browsers will use (e.g. 192.168.1.20:8765)", where="--bind")
    tls = tls_files(args.tls_cert, args.tls_key)
    if tls is None and not is_loopback(host) and not args.insecure_http:
        raise BadInput(f"{host} is reachable from the network, and over plain HTTP the login token and the patients' "
                       "pages would cross it in clear: give --tls-cert and --tls-key (a certificate naming "
                       f"{host}), or --insecure-http on a network no one else can reach", where="--bind")
    axes = parse_axes(args.sim_axes, "--sim-axes") if args.sim_axes is not None else None
    rig = RigSpec(args.rig, axes, config=args.rig_config, state_dir=args.state_dir)
    absent = None
    try:
        rig.check()                                       # a bad --rig or --sim-axes before anything listens
    except BadInput as exc:
        if exc.where != "--rig" or rig.simulated:
            raise
        absent = str(exc)                                 # a port not there yet: the pages say so until it is
    rig.limits()                                          # and a bad RIG.toml
    work = Path(args.work) if args.work else Path(args.state_dir or state_dir()) / WORK_NAME
    from ankle_ocp.app.console.server import Console, ConsoleConfig, build_app  # local import: the web stack and the record
    loopback = is_loopback(host)
    sock = _listen(host, port)
    config = ConsoleConfig(host=host, port=sock.getsockname()[1], rig=rig, work=work, token=new_token(),
                           login_required=not loopback, db=args.db, tls=tls is not None)
    console = Console(config)
    app = build_app(console)
    shown = f"[{host}]" if ":" in host else host
    url = f"{'https' if tls else 'http'}://{shown}:{config.port}/"
    if loopback:
        print(f"ankle-ocp serve: the console is at {url} (this computer only; rig {args.rig}; visits in {work})",
              flush=True)
    else:
        print(f"ankle-ocp serve: the console is at {url}login?token={config.token}\n"
              f"  listening on {host}: every page needs this token (give it once per browser); rig {args.rig}"
              + ("" if tls else "\n  plain HTTP (--insecure-http): the token and the pages cross the network in clear"),
              flush=True)
    if absent:
        print(f"ankle-ocp serve: the rig is absent for now: {absent}", file=sys.stderr, flush=True)
    _run(app, sock, tls)
    return 0


def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise BadInput(f"cannot listen on {host}:{port} ({exc.strerror}): another program uses it, or the address "
                       "is not this computer's", where="--bind") from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def _run(app, sock: socket.socket, tls: tuple[str, str] | None) -> None:
    import uvicorn  # local import: the ASGI server, needed by this command only
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    config = uvicorn.Config(app, log_level="warning", access_log=False, ws="websockets-sansio", lifespan="on",
                            timeout_graceful_shutdown=3, ssl_certfile=tls[0] if tls else None,
                            ssl_keyfile=tls[1] if tls else None)
    uvicorn.Server(config).run(sockets=[sock])

