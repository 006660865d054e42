"""The real rig (or anything speaking hil/PROTOCOL.md) on a serial port, via pyserial.

``SerialRig("/dev/ttyACM0")`` -- 250000 baud 8N1. A background thread reads and decodes frames:
telemetry is kept as the latest sample plus a bounded history, replies (ACK/NACK/HELLO_REPLY/
STATUS) are matched to requests by sequence number. Commands other than ``send_setpoint`` and
``heartbeat`` wait for their ACK and raise :class:`~hil.base.RigRefused` on a NACK.

The firmware's communication watchdog (200 ms) is fed by every valid frame. By default nothing is
sent behind your back: a host that stops streaming (or hangs) lets the firmware stop the motors,
which is the point. Call :meth:`heartbeat` while idle, or pass ``auto_heartbeat=True`` to have a
thread send one every 50 ms when nothing else was sent (masks a hung main thread; use with care).
"""
from __future__ import annotations

import threading
import time

from ankle_ocp.faults import fault_names
from hil import protocol as P
from hil.base import FirmwareInfo, Rig, RigError, RigRefused, RigStatus, RigVersionMismatch, Telemetry, TelemetryHistory

DEFAULT_BAUD = 250000


class SerialRig(Rig):
    """Rig back-end over a serial port (real Mega2560 or the emulator's pty)."""

    backend_name = "serial"

    def __init__(self, port: str, baudrate: int = DEFAULT_BAUD, reply_timeout_s: float = 0.5,
                 connect_timeout_s: float = 4.0, protocol_version: int = P.PROTOCOL_VERSION,
                 auto_heartbeat: bool = False, history: int = 20000):
        self.port = port
        self.baudrate = baudrate
        self.reply_timeout_s = reply_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.protocol_version = protocol_version
        self.auto_heartbeat = auto_heartbeat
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

    # ---- link ----------------------------------------------------------------------------
    def _open(self):
        import serial  # local import: pyserial, only needed for a real serial port
        try:
            self._ser = serial.Serial(self.port, self.baudrate, timeout=0.02, write_timeout=1.0)
        except (serial.SerialException, OSError) as exc:
            raise RigError(f"cannot open serial port {self.port} at {self.baudrate} baud: {exc}")

    def connect(self) -> FirmwareInfo:
        if self._ser is None:
            self._open()
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name="rig-reader", daemon=True)
        self._reader.start()
        self._write(b"\x00")                       # terminate any partial frame in the firmware
        deadline = time.monotonic() + self.connect_timeout_s
        reply = None
        while time.monotonic() < deadline and reply is None:
            # a real board may still be in its bootloader after the port opened (DTR reset)
            seq = self._send(P.HELLO, bytes([self.protocol_version & 0xFF]))
            reply = self._wait_reply(seq, 0.3, raise_on_timeout=False)
        if reply is None:
            self.close()
            raise RigError(f"no HELLO_REPLY from {self.port} within {self.connect_timeout_s:.1f} s "
                           f"(tried HELLO protocol {self.protocol_version} at {self.baudrate} baud; "
                           "is the ankle-rig firmware flashed and the port right?)")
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
            backend=f"{self.backend_name}:{self.port}")
        if self.auto_heartbeat:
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
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser = None
        self.info = None

    def _write(self, data: bytes) -> None:
        if self._ser is None:
            raise RigError(f"rig on {self.port} is not connected")
        with self._wlock:
            try:
                self._ser.write(data)
            except Exception as exc:
                raise RigError(f"write to {self.port} failed: {exc}")
            self.bytes_tx += len(data)
            self._last_tx = time.monotonic()

    def send_raw(self, data: bytes) -> None:
        """Write raw bytes to the link (tests: corrupted frames, fuzzing)."""
        self._write(bytes(data))

    def _next_seq(self) -> int:
        with self._wlock:
            self._seq = (self._seq + 1) & 0xFF
            return self._seq

    def _send(self, type_: int, body: bytes = b"") -> int:
        seq = self._next_seq()
        with self._cv:
            self._replies.pop(seq, None)
        self._write(P.encode(type_, seq, body))
        self.frames_tx += 1
        return seq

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
        for attempt in range(retries + 1):
            seq = self._send(type_, body)
            rep = self._wait_reply(seq, self.reply_timeout_s, raise_on_timeout=attempt == retries)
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
            now = time.monotonic()
            self.bytes_rx += len(data)
            for res in self.decoder.feed(data):
                if isinstance(res, P.Rejected):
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
        c = self._cpr
        tm = Telemetry(
            seq=msg.seq, t_s=f.millis / 1000.0,
            psi_deg=f.counts[0] * 360.0 / c[0], theta_deg=f.counts[1] * 360.0 / c[1],
            phi_deg=f.counts[2] * 360.0 / c[2],
            psi_cmd_deg=f.cmd_q8[0] / 256.0 * 360.0 / c[0],
            theta_cmd_deg=f.cmd_q8[1] / 256.0 * 360.0 / c[1],
            duty=(f.duty[0] / 255.0, f.duty[1] / 255.0), fault=f.fault,
            enabled=bool(f.flags & P.FLAG_ENABLED), loop_count=f.loop_count, counts=f.counts,
            host_time_s=now, fault_names=fault_names(f.fault))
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
        self._request(P.ENABLE, what="ENABLE")

    def disable(self) -> None:
        self._request(P.DISABLE, what="DISABLE", retries=2)

    def zero(self) -> None:
        self._request(P.ZERO, what="ZERO")

    def send_setpoint(self, psi_deg: float, theta_deg: float,
                      duration_s: float | None = None, wait: bool = False) -> None:
        """Stream one setpoint. ``wait=True`` waits for the firmware's ACK (raises RigRefused on a
        NACK); otherwise a refusal is raised by the next call."""
        if self._refused:
            code = self._refused.pop(0)
            self._refused.clear()
            raise RigRefused(f"rig refused a setpoint: {code} -- {P.NACK_TEXT.get(code, code)}",
                             reason=code)
        dur_ms = 0 if duration_s is None else int(round(duration_s * 1000.0))
        if not 0 <= dur_ms <= 60000:
            raise RigError(f"setpoint duration {duration_s} s outside 0..60 s")
        body = P.struct.pack("<iiH", int(round(psi_deg * 100.0)), int(round(theta_deg * 100.0)),
                             dur_ms)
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
