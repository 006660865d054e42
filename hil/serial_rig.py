"""The real rig (or anything speaking hil/PROTOCOL.md) on a serial port, via pyserial.

``SerialRig("/dev/ttyACM0")`` -- 250000 baud 8N1, protocol 3 (hil/PROTOCOL.md). The port is opened
exclusively (a second opener is refused, naming the process that holds it) and without the DTR
auto-reset where pyserial can. Every frame carries the session token from the HELLO_REPLY and a
strictly increasing 32-bit sequence number. A background thread reads and decodes frames:
telemetry is kept as the latest sample plus a bounded history, replies (ACK/NACK/HELLO_REPLY/
STATUS) are matched to requests by sequence number. Commands other than ``send_setpoint`` and
``heartbeat`` wait for their ACK and raise :class:`~hil.base.RigRefused` on a NACK.

The firmware's communication watchdog (200 ms) is fed by every valid frame. By default nothing is
sent behind your back: a host that stops streaming (or hangs) lets the firmware stop the motors,
which is the point. Call :meth:`heartbeat` while idle, or pass ``auto_heartbeat=True`` to have a
thread send one every 50 ms when nothing else was sent (masks a hung main thread; use with care).
"""
from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from typing import Callable, Sequence

from ankle_ocp.faults import fault_names
from hil import protocol as P
from hil.base import (FirmwareInfo, Rig, RigBusy, RigError, RigRefused, RigStatus, RigVersionMismatch, Telemetry,
                      TelemetryHistory, bounds_cdeg, limit_ma, wait_calibrated)

DEFAULT_BAUD = 250000


class BoardClock:
    """The board's own time, as its telemetry stamps it, for the host to schedule on (``rig.clock``,
    see :func:`hil.stream.rig_clock`).

    A real board keeps real time and this clock runs with the wall clock. The firmware under a
    simulator on a slow machine (simavr at 0.6-0.9x) lives slower, and a host pacing its setpoints on
    the wall clock would stream a plan faster than planned in the firmware's time. The clock runs at
    the board's rate: the slope of its stamps against their arrival, taken from the least-delayed
    frame of each :attr:`BIN_S` (serial latency only ever adds), never faster than the wall clock.
    With no telemetry for :attr:`STALL_S` it runs at the wall clock's rate, so a lost board is noticed
    in time; a board that restarts (its time goes back) is measured afresh."""

    realtime = True
    BIN_S = 0.1                 #: one lowest-delay frame per bin
    BINS = 20                   #: the rate is measured over the last BINS bins (2 s) ...
    MIN_BINS = 4                #: ... once there are MIN_BINS (0.4 s of telemetry)
    STALL_S = 0.25
    MIN_RATE = 0.2

    def __init__(self, wall: Callable[[], float] = time.monotonic):
        self._wall_fn = wall
        self._lock = threading.Lock()
        self._bins: collections.deque[tuple[float, float]] = collections.deque(maxlen=self.BINS)
        self._bin: tuple[float, float, float] | None = None    # (start, wall, wall - board) of the open bin
        self._board: float | None = None     # the board's last stamp
        self._frame = -float("inf")          # the wall time of the last frame
        self.rate = 1.0                      #: the board's time per wall-clock second
        self._wall = wall()
        self._t = self._wall

    def observe(self, board_s: float, wall: float | None = None) -> None:
        """A telemetry frame stamped ``board_s`` by the board arrived at wall time ``wall``."""
        wall = self._wall_fn() if wall is None else wall
        with self._lock:
            if self._board is not None and board_s < self._board:      # the board restarted
                self._bins.clear()
                self._bin = None
                self.rate = 1.0
            self._board, self._frame, off = board_s, wall, wall - board_s
            if self._bin is None or wall - self._bin[0] >= self.BIN_S:
                if self._bin is not None:
                    self._bins.append(self._bin[1:])
                    self._rate_from_bins()
                self._bin = (wall, wall, off)
            elif off < self._bin[2]:
                self._bin = (self._bin[0], wall, off)

    def _rate_from_bins(self) -> None:
        if len(self._bins) < self.MIN_BINS:
            return
        n = len(self._bins)
        mw = sum(w for w, _ in self._bins) / n
        mo = sum(o for _, o in self._bins) / n
        sww = sum((w - mw) ** 2 for w, _ in self._bins)
        if sww > 0:
            slope = sum((w - mw) * (o - mo) for w, o in self._bins) / sww      # the delay's growth per second
            self.rate = min(1.0, max(self.MIN_RATE, 1.0 - slope))

    @property
    def measured(self) -> bool:
        """Whether the board's rate is measured (until then the clock runs at the wall clock's)."""
        return len(self._bins) >= self.MIN_BINS

    def settle(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) until the board's rate is measured: a host that moved at once
        would move at the wall clock's rate."""
        deadline = time.monotonic() + timeout_s
        while not self.measured and time.monotonic() < deadline:
            time.sleep(0.02)

    def now(self) -> float:
        with self._lock:
            wall = self._wall_fn()
            rate = self.rate if wall - self._frame <= self.STALL_S else 1.0
            self._t += (wall - self._wall) * rate
            self._wall = wall
            return self._t

    def sleep_until(self, t: float) -> None:
        while (d := t - self.now()) > 0:
            time.sleep(d)                   # the board's time never runs ahead of the wall clock's

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.now() + max(0.0, dt))


class SerialRig(Rig):
    """Rig back-end over a serial port (real Mega2560 or the emulator's pty)."""

    backend_name = "serial"

    def _stamp(self) -> float:
        """When a frame arrived, on the host's scheduling clock (:func:`hil.stream.rig_clock`)."""
        return self.clock.now()

    def __init__(self, port: str, baudrate: int = DEFAULT_BAUD, reply_timeout_s: float = 0.5,
                 connect_timeout_s: float = 4.0, protocol_version: int = P.PROTOCOL_VERSION,
                 auto_heartbeat: bool = False, history: int = 20000):
        self.port = port
        self.baudrate = baudrate
        self.reply_timeout_s = reply_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.protocol_version = protocol_version
        self.auto_heartbeat = auto_heartbeat
        self.clock = BoardClock()        #: the host schedules on the board's time
        self.info: FirmwareInfo | None = None
        self.hello: P.HelloReply | None = None
        self._ser = None
        self._seq = 0
        self._wlock = threading.Lock()
        self._cv = threading.Condition()
        self._replies: dict[int, tuple[float, P.Message]] = {}
        self._latest: Telemetry | None = None
        self._history = TelemetryHistory(history)
        self._refused: list[str] = []
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._hb: threading.Thread | None = None
        self._last_tx = 0.0
        self.decoder = P.StreamDecoder(P.D2H_BODY_LEN)
        self.bytes_rx = 0
        self.bytes_tx = 0
        self.frames_tx = 0
        self._cpr = (1440, 1440, 4096)
        self._reader_error: BaseException | None = None
        self.token = 0                   #: session token from the HELLO_REPLY
        self.session_no: int | None = None   #: the firmware's session number (tag of its frames)
        self._taken_over: int | None = None  #: a device frame with another session number

    # ---- link ----------------------------------------------------------------------------
    def _open(self):
        import serial  # local import: pyserial, only needed for a real serial port
        ser = serial.Serial()
        ser.port = self.port
        ser.baudrate = self.baudrate
        ser.timeout = 0.02
        ser.write_timeout = 1.0
        ser.exclusive = True             # flock(LOCK_EX | LOCK_NB): a second opener is refused
        ser.dsrdtr = False
        ser.rtscts = False
        ser.dtr = False                  # applied at open: no auto-reset of the board where the
        ser.rts = False                  # USB serial chip honours it (Linux still raises DTR on open)
        try:
            ser.open()
        except (serial.SerialException, OSError) as exc:
            holder = port_holders(self.port)
            if holder or "lock" in str(exc).lower() or "busy" in str(exc).lower():
                raise RigBusy(f"serial port {self.port} is busy: {holder or 'another process holds it'} "
                               f"(the rig is driven by one process at a time; close the other one first)")
            raise RigError(f"cannot open serial port {self.port} at {self.baudrate} baud: {exc}")
        try:                             # also refuse plain open()s of the tty (not for root)
            import fcntl  # local import: POSIX only (no fcntl on Windows, where pyserial also runs)
            import termios  # local import: POSIX only
            fcntl.ioctl(ser.fileno(), termios.TIOCEXCL)
        except (ImportError, OSError, AttributeError, ValueError):
            pass
        self._ser = ser

    def connect(self) -> FirmwareInfo:
        if self._ser is None:
            self._open()
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name="rig-reader", daemon=True)
        self._reader.start()
        self._write(b"\x00")                       # terminate any partial frame in the firmware
        info = self.handshake(self.connect_timeout_s)
        self.clock.settle(self.connect_timeout_s)
        return info

    def handshake(self, timeout_s: float | None = None) -> FirmwareInfo:
        """HELLO on the open link: a new session (new token, seq from 1, bounds and homing
        cleared in the firmware). The firmware ignores a HELLO while its motors are enabled."""
        timeout_s = self.connect_timeout_s if timeout_s is None else timeout_s
        with self._wlock:
            self._seq = 0
            self.token = 0
            self.session_no = None
            self._taken_over = None
        deadline = time.monotonic() + timeout_s
        reply = None
        while time.monotonic() < deadline and reply is None:
            # a real board may still be in its bootloader after the port opened (DTR reset)
            seq = self._send(P.HELLO, bytes([self.protocol_version & 0xFF]))
            reply = self._wait_reply(seq, 0.3, raise_on_timeout=False)
        if reply is None:
            self.close()
            raise RigError(f"no HELLO_REPLY from {self.port} within {timeout_s:.1f} s "
                           f"(tried HELLO protocol {self.protocol_version} at {self.baudrate} baud; "
                           "is the ankle-rig firmware flashed and the port right? A firmware of "
                           "another protocol version, or one whose motors are enabled by another "
                           "session, does not answer)")
        if reply.type != P.HELLO_REPLY:
            self.close()
            raise RigError(f"unexpected reply {reply.name} to HELLO from {self.port}")
        h = P.parse_hello_reply(reply.body)
        self.hello = h
        if h.protocol_version != self.protocol_version or not h.version_ok:
            self.close()
            raise RigVersionMismatch(
                f"protocol version mismatch on {self.port}: firmware {h.firmware_version} speaks "
                f"protocol {h.protocol_version}, this host speaks protocol {self.protocol_version}; "
                "flash the firmware from this checkout (make -C hil firmware) or update the host")
        with self._wlock:
            self.token = h.token
            self.session_no = reply.tag
        cpr = h.counts_per_rev
        self._cpr = cpr
        deg = [360.0 / c for c in cpr]
        self.info = FirmwareInfo(
            protocol_version=h.protocol_version, firmware_version=h.firmware_version,
            counts_per_rev=cpr, control_rate_hz=h.control_rate_hz,
            setpoint_rate_hz=h.setpoint_rate_hz,
            limit_deg=((h.limits_counts[0][0] * deg[0], h.limits_counts[0][1] * deg[0]),
                       (h.limits_counts[1][0] * deg[1], h.limits_counts[1][1] * deg[1])),
            max_velocity_dps=(h.vmax_counts_s[0] * deg[0], h.vmax_counts_s[1] * deg[1]),
            max_acceleration_dps2=(h.amax_counts_s2[0] * deg[0], h.amax_counts_s2[1] * deg[1]),
            backend=f"{self.backend_name}:{self.port}", session=reply.tag,
            current_ceiling_a=h.current_ceiling_ma / 1000.0)
        if self.auto_heartbeat and self._hb is None:
            self._hb = threading.Thread(target=self._hb_loop, name="rig-heartbeat", daemon=True)
            self._hb.start()
        return self.info

    def close(self) -> None:
        if self._ser is not None and self.info is not None:
            try:
                self._send(P.DISABLE)
            except Exception:
                pass
        self._stop.set()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        if self._hb is not None:
            self._hb.join(timeout=1.0)
        if self._ser is not None:
            try:                         # drop TIOCEXCL (it outlives us if another fd keeps the
                # tty open, e.g. the emulator's own end of its pty)
                import fcntl  # local import: POSIX only (no fcntl on Windows, where pyserial also runs)
                import termios  # local import: POSIX only
                fcntl.ioctl(self._ser.fileno(), termios.TIOCNXCL)
            except Exception:
                pass
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser = None
        self.info = None

    def _write(self, data: bytes | Callable[[], bytes]) -> None:
        """Write ``data`` to the port under the write lock; a callable makes the bytes inside the
        lock (a frame whose seq must not be overtaken by another thread's)."""
        if self._ser is None:
            raise RigError(f"rig on {self.port} is not connected")
        with self._wlock:
            data = data() if callable(data) else data
            try:
                self._ser.write(data)
            except Exception as exc:
                raise RigError(f"write to {self.port} failed: {exc}")
            self.bytes_tx += len(data)
            self._last_tx = time.monotonic()

    def send_raw(self, data: bytes) -> None:
        """Write raw bytes to the link (tests: corrupted frames, fuzzing)."""
        self._write(bytes(data))

    def _send(self, type_: int, body: bytes = b"") -> int:
        """Encode with the next seq and the session token and write, atomically: the firmware
        refuses a seq not greater than the last it accepted, so two threads must not reorder."""
        sent = []

        def frame() -> bytes:
            if self._seq >= P.SEQ_MAX:
                raise RigError("sequence numbers of this session are used up; reconnect (new HELLO)")
            self._seq += 1
            sent.append(self._seq)
            with self._cv:
                self._replies.pop(self._seq, None)
            return P.encode(type_, self._seq, body, 0 if type_ == P.HELLO else self.token)

        self._write(frame)
        self.frames_tx += 1
        return sent[0]

    def _check_session(self) -> None:
        if self._taken_over is not None:
            raise RigError(f"the rig on {self.port} started another session (number {self._taken_over}, "
                           f"ours was {self.session_no}): another sender did a HELLO on the port; "
                           "this session's frames are refused now (reconnect to start a new one)")

    def _wait_reply(self, seq: int, timeout: float, raise_on_timeout: bool = True):
        deadline = time.monotonic() + timeout
        with self._cv:
            while seq not in self._replies:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    if raise_on_timeout:
                        raise RigError(f"no reply from the rig on {self.port} within {timeout:.2f} s "
                                       f"(link lost or firmware not running?)")
                    return None
                self._cv.wait(left)
            return self._replies.pop(seq)[1]

    def _request(self, type_: int, body: bytes = b"", what: str = "", retries: int = 1):
        what = what or P.TYPE_NAMES.get(type_, hex(type_))
        self._check_session()
        for attempt in range(retries + 1):
            seq = self._send(type_, body)
            rep = self._wait_reply(seq, self.reply_timeout_s, raise_on_timeout=attempt == retries)
            if rep is not None and rep.type in (P.ACK, P.NACK) and rep.body[:1] != bytes([type_]):
                rep = None                  # a reply to something else with this seq: not ours
                if attempt == retries:
                    raise RigError(f"no matching reply to {what} from the rig on {self.port}")
            if rep is not None:
                break
        if rep.type == P.NACK:
            _, code = P.parse_nack(rep.body)
            tm = self._latest
            extra = f" (faults: {', '.join(tm.fault_names)})" if tm is not None and tm.fault else ""
            raise RigRefused(f"rig refused {what}: {code} -- {P.NACK_TEXT.get(code, code)}{extra}",
                             code=rep.body[1], reason=code)
        return rep

    # ---- reader ---------------------------------------------------------------------------
    def _read_loop(self) -> None:
        ser = self._ser
        while not self._stop.is_set():
            try:
                data = ser.read(ser.in_waiting or 1)
            except Exception as exc:  # port vanished
                self._reader_error = exc
                with self._cv:
                    self._cv.notify_all()
                return
            if not data:
                continue
            now = self._stamp()
            self.bytes_rx += len(data)
            for res in self.decoder.feed(data):
                if isinstance(res, P.Rejected):
                    continue
                if self.session_no is not None and res.tag != self.session_no:
                    self._taken_over = res.tag      # another HELLO started a new session
                    continue
                if res.type == P.TELEMETRY:
                    self._on_telemetry(res, now)
                else:
                    if res.type == P.NACK and res.body[0] == P.SETPOINT:
                        _, code = P.parse_nack(res.body)
                        self._refused.append(code)
                    with self._cv:
                        self._replies[res.seq] = (now, res)
                        if len(self._replies) > 64:
                            oldest = min(self._replies, key=lambda k: self._replies[k][0])
                            self._replies.pop(oldest)
                        self._cv.notify_all()

    def _on_telemetry(self, msg: P.Message, now: float) -> None:
        f = P.parse_telemetry(msg.body)
        self.clock.observe(f.millis / 1000.0)
        c = self._cpr
        tm = Telemetry(
            seq=msg.seq, t_s=f.millis / 1000.0,
            psi_deg=f.counts[0] * 360.0 / c[0], theta_deg=f.counts[1] * 360.0 / c[1],
            phi_deg=f.counts[2] * 360.0 / c[2],
            psi_cmd_deg=f.cmd_q16[0] / 65536.0 * 360.0 / c[0],
            theta_cmd_deg=f.cmd_q16[1] / 65536.0 * 360.0 / c[1],
            duty=(f.duty[0] / 255.0, f.duty[1] / 255.0), fault=f.fault,
            enabled=bool(f.flags & P.FLAG_ENABLED), loop_count=f.loop_count, counts=f.counts,
            host_time_s=now, fault_names=fault_names(f.fault), zeroed=bool(f.flags & P.FLAG_ZEROED),
            current_a=(f.current_ma[0] / 1000.0, f.current_ma[1] / 1000.0), backoff=bool(f.flags & P.FLAG_BACKOFF))
        with self._cv:
            self._latest = tm
            self._history.append(tm)
            self._cv.notify_all()

    def _hb_loop(self) -> None:
        while not self._stop.wait(0.05):
            if time.monotonic() - self._last_tx > 0.05:
                try:
                    self._send(P.HEARTBEAT)
                except RigError:
                    return

    # ---- commands -----------------------------------------------------------------------
    def enable(self) -> None:
        self._refused.clear()
        wait_calibrated(lambda: self._request(P.ENABLE, what="ENABLE"), self.clock.sleep)

    def disable(self) -> None:
        self._request(P.DISABLE, what="DISABLE", retries=2)

    def zero(self) -> None:
        self._request(P.ZERO, what="ZERO")

    def home_begin(self) -> None:
        self._request(P.HOME_BEGIN, what="HOME_BEGIN")

    def home_end(self) -> None:
        self._request(P.HOME_END, what="HOME_END", retries=2)

    def set_bounds(self, psi_deg: tuple[float, float], theta_deg: tuple[float, float],
                   current_limit_a: Sequence[float] | float | None = None) -> None:
        """SET_BOUNDS: this session's gimbal box (degrees; rounded outwards to 0.01 deg) and each
        motor's current limit (A; default hil.base.DEFAULT_CURRENT_LIMIT_A)."""
        p, t, lim = bounds_cdeg(psi_deg), bounds_cdeg(theta_deg), limit_ma(current_limit_a)
        self._request(P.SET_BOUNDS, P.bounds_body(p, t, lim),
                      what=f"SET_BOUNDS psi [{p[0] / 100:g}, {p[1] / 100:g}] theta "
                           f"[{t[0] / 100:g}, {t[1] / 100:g}] deg, current limits {lim[0] / 1000:g} / "
                           f"{lim[1] / 1000:g} A")

    def send_setpoint(self, psi_deg: float, theta_deg: float,
                      duration_s: float | None = None, wait: bool = False) -> None:
        """Stream one setpoint. ``wait=True`` waits for the firmware's ACK (raises RigRefused on a
        NACK); otherwise a refusal is raised by the next call."""
        self._check_session()
        if self._refused:
            code = self._refused.pop(0)
            self._refused.clear()
            raise RigRefused(f"rig refused a setpoint: {code} -- {P.NACK_TEXT.get(code, code)}",
                             reason=code)
        dur_ms = 0 if duration_s is None else int(round(duration_s * 1000.0))
        if not 0 <= dur_ms <= 60000:
            raise RigError(f"setpoint duration {duration_s} s outside 0..60 s")
        body = P.setpoint_body(int(round(psi_deg * 100.0)), int(round(theta_deg * 100.0)), dur_ms)
        if wait:
            self._refused.clear()
            try:
                self._request(P.SETPOINT, body,
                              what=f"SETPOINT ({psi_deg:.2f}, {theta_deg:.2f}) deg")
            finally:
                self._refused.clear()
        else:
            self._send(P.SETPOINT, body)

    def telemetry(self, timeout_s: float = 1.0) -> Telemetry:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._latest is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RigError(f"no telemetry from the rig on {self.port} within "
                                   f"{timeout_s:.2f} s")
                self._cv.wait(left)
            return self._latest

    def next_telemetry(self, timeout_s: float = 1.0) -> Telemetry:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            n0 = self._history.count
            while self._history.count == n0:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RigError(f"no new telemetry from {self.port} within {timeout_s:.2f} s")
                self._cv.wait(left)
            return self._latest

    def drain_telemetry(self) -> list[Telemetry]:
        with self._cv:
            return self._history.drain()

    def estop(self) -> None:
        # fire several times without waiting first: the stop must not depend on one frame
        for _ in range(2):
            self._send(P.ESTOP)
        self._request(P.ESTOP, what="ESTOP", retries=2)

    def clear_fault(self) -> None:
        self._request(P.CLEAR_FAULT, what="CLEAR_FAULT")

    def heartbeat(self) -> None:
        self._send(P.HEARTBEAT)

    def set_telemetry_rate(self, hz: int) -> None:
        self._request(P.SET_TELEMETRY_RATE, P.struct.pack("<H", int(hz)),
                      what=f"SET_TELEMETRY_RATE {hz}")

    def status(self) -> RigStatus:
        rep = self._request(P.GET_STATUS, what="GET_STATUS")
        if rep.type != P.STATUS:
            raise RigError(f"unexpected reply {rep.name} to GET_STATUS")
        return RigStatus(**P.parse_status(rep.body))


def port_holders(port: str) -> str:
    """Who holds ``port``: the flock owner from /proc/locks, else the processes with it open
    (/proc/*/fd); '' if unknown (not Linux, no permission)."""
    try:
        real = os.path.realpath(port)
        st = os.stat(real)
    except OSError:
        return ""
    me = os.getpid()

    def describe(pid: int) -> str:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmd = "?"
        who = "this process" if pid == me else "process"
        return f"{who} {pid} ({cmd[:120]})"

    pids: list[int] = []
    try:                                      # flock holders: "1: FLOCK ADVISORY WRITE pid maj:min:ino ..."
        with open("/proc/locks") as f:
            for ln in f:
                parts = ln.split()
                if len(parts) >= 6 and parts[1] == "FLOCK":
                    try:
                        ino = int(parts[5].split(":")[2])
                        pid = int(parts[4])
                    except (IndexError, ValueError):
                        continue
                    if ino == st.st_ino and pid not in pids:
                        pids.append(pid)
    except OSError:
        pass
    if pids:
        return "locked by " + ", ".join(describe(p) for p in pids)
    found: list[int] = []
    with contextlib.suppress(OSError):
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            with contextlib.suppress(OSError):
                for fd in os.listdir(f"/proc/{d}/fd"):
                    with contextlib.suppress(OSError):
                        if os.path.realpath(f"/proc/{d}/fd/{fd}") == real:
                            found.append(int(d))
                            break
    if found:
        return "open in " + ", ".join(describe(p) for p in found[:5])
    return ""
