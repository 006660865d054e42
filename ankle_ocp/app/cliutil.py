"""Small helpers shared by the sub-commands: parsing axis lists, guarding output files, progress."""
from __future__ import annotations

import argparse
import datetime
import math
import sys
from pathlib import Path

from ankle_ocp.errors import BadInput
from ankle_ocp.rom import Rom


def parse_axes(text: str, option: str = "--axes") -> tuple[float, float, float, float]:
    """``"TZ,TY,PZ,PY"`` in degrees → four floats, with a message a clinician can act on."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise BadInput(f"expected four comma-separated angles theta_z,theta_y,phi_z,phi_y in degrees (e.g. 10,79,42,22), got {text!r}", where=option)
    vals = []
    for name, p in zip(("theta_z", "theta_y", "phi_z", "phi_y"), parts):
        try:
            v = float(p)
        except ValueError:
            raise BadInput(f"{name}: expected a number in degrees, got {p!r}", where=option) from None
        if not math.isfinite(v):
            raise BadInput(f"{name}: expected a finite number, got {p!r}", where=option)
        vals.append(v)
    for name, v in zip(("theta_z", "phi_z"), (vals[0], vals[2])):
        if abs(v) > 90:
            raise BadInput(f"{name} = {v:g} deg: the elevation of an axis lies in [-90, 90] deg", where=option)
    return tuple(vals)  # type: ignore[return-value]


#: file kinds the overwrite guard recognises (:func:`file_kind`); recorded data is never replaced
RECORDED = ("session", "run log")
#: the name endings each kind of output is written under (another needs ``--force``)
EXTENSIONS = {"session": (".csv",), "run log": (".csv",), "plan": (".csv",), "pattern": (".csv",),
              "model JSON": (".json",), "URDF": (".urdf",), "OpenSim model": (".osim",),
              "OpenSim motion": (".mot",), "HTML report": (".html", ".htm"), "rom assessment": (".json",)}


def file_kind(path: Path) -> str | None:
    """What an existing file is, from its first bytes: session, run log, plan, pattern, model JSON,
    URDF, OpenSim model or motion, HTML report; ``None`` if none of these."""
    try:
        with open(path, "rb") as f:
            head = f.read(65536).decode("utf-8-sig", errors="replace")
    except OSError:
        return None
    s = head.lstrip()
    if s.startswith("{"):
        if '"ankle-ocp rom assessment"' in head:
            return "rom assessment"
        return "model JSON" if '"ttj"' in head or '"schema"' in head else "JSON file"
    low = s[:2000].lower()
    if "<robot" in low:
        return "URDF"
    if "<opensimdocument" in low:
        return "OpenSim model"
    if "\nendheader" in low:
        return "OpenSim motion"
    if low.startswith(("<!doctype html", "<html")):
        return "HTML report"
    line = next((ln for ln in s.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    cols = {c.strip() for c in line.split(",")}
    if "psi_cmd_deg" in cols:
        return "run log"
    if {"alpha_deg", "segment"} <= cols:
        return "plan"
    if {"psi_deg", "theta_deg", "phi_deg"} <= cols:
        return "session"
    if {"psi_deg", "theta_deg"} <= cols:
        return "pattern"
    return None


def output_path(path: str | Path, force: bool, option: str = "--out", default_name: str | None = None, *,
                kind: str | None = None, inputs=()) -> Path:
    """Refuse to overwrite an existing file unless ``--force``: recorded data is never lost.

    An output named with another ending than its kind's (:data:`EXTENSIONS`: ``--out model.csv`` for a
    model JSON) is refused unless ``--force``. Even with ``--force`` an output never replaces an input of the same command (``inputs``), nor a
    file of another kind than ``kind`` (a recorded session or run log above all): ``--force``
    replaces only an earlier output of the same kind.

    With ``default_name``, a folder (an existing directory, or a path ending in ``/``) means "the
    session folder": the stage's standard file name inside it (``session.csv``, ``model.json``,
    ``plan.csv``, ``run_log.csv``; see :mod:`ankle_ocp.app.session_folder`).
    """
    p = Path(path)
    if default_name and (p.is_dir() or str(path).endswith(("/", "\\"))):
        p.mkdir(parents=True, exist_ok=True)
        p = p / default_name
    if kind in EXTENSIONS and p.suffix.lower() not in EXTENSIONS[kind] and not force:
        raise BadInput(f"this writes a {kind}; expected a name ending in {' or '.join(EXTENSIONS[kind])} "
                       "(pass --force to use this name anyway)", file=str(p), where=option)
    for src in inputs:
        try:
            same = Path(src).exists() and p.exists() and p.samefile(src)
        except OSError:
            same = False
        if same:
            raise BadInput(f"is an input of this command ({src}); the output must go to another file",
                           file=str(p), where=option)
    if p.exists() and not force:
        raise BadInput("already exists; pass --force to overwrite it", file=str(p), where=option)
    if p.exists() and p.is_dir():
        raise BadInput("is a directory, expected a file name", file=str(p), where=option)
    if p.exists() and kind is not None:
        found = file_kind(p)
        if found is not None and found != kind:
            what = "recorded data, never replaced" if found in RECORDED else f"not a {kind}"
            raise BadInput(f"is a {found} ({what}): --force replaces only an earlier {kind}; choose another name",
                           file=str(p), where=option)
    if not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    return p


def serial_ports() -> list[str]:
    """The serial ports this computer has now (pyserial's list_ports), e.g. ``/dev/ttyACM0``."""
    from serial.tools import list_ports  # local import: pyserial's port scan, needed only for a missing --rig port

    return sorted(p.device for p in list_ports.comports())


def check_port(spec: str, option: str = "--rig") -> None:
    """A serial port path that does not exist: one line listing the ports that do. (Windows ``COMn``
    and pyserial URLs such as ``socket://`` are left to the serial back-end.)"""
    if "://" in spec or spec.upper().startswith("COM") or Path(spec).exists():
        return
    ports = serial_ports()
    have = f"the serial ports here are: {', '.join(ports)}" if ports else \
        "no serial port is present (is the board plugged in and powered?)"
    raise BadInput(f"no such serial port {spec!r}; {have}; or use sim or emulator", where=option)


def old_rig_spelling(p: argparse.ArgumentParser) -> None:
    """A command that reads RIG.toml as ``--rig-config`` keeps ``--rig`` (its old spelling) only to
    refuse it with a hint: ``--rig`` is the rig back-end in every command."""
    p.add_argument("--rig", dest="old_rig", default=None, help=argparse.SUPPRESS)


def refuse_old_rig_spelling(args: argparse.Namespace, command: str) -> None:
    """The hint for ``--rig RIG.toml`` (exit 2, one line)."""
    if getattr(args, "old_rig", None) is not None:
        raise BadInput(f"is the rig back-end (sim, emulator or a serial port) in every command, and '{command}' "
                       f"drives no rig: give the gimbal limits RIG.toml as --rig-config {args.old_rig}", where="--rig")


def _number(value: str, ok, expected: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not (math.isfinite(v) and ok(v)):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {value!r}")
    return v


def positive(value: str) -> float:
    """argparse type: a finite number > 0."""
    return _number(value, lambda v: v > 0, "a positive number")


def non_negative(value: str) -> float:
    """argparse type: a finite number >= 0."""
    return _number(value, lambda v: v >= 0, "a number >= 0")


class Progress:
    """The one progress display of the commands (rich).

    On stderr and gone when done: a bar with the time remaining when the total is known (``run``,
    ``acquire``), else a spinner showing the current step (:meth:`say`; ``design``). With a
    ``console`` it is one step of the demo's log, kept on screen: spinner, label, bar, then the
    count (``unit="samples"``), seconds done of the total (``unit="s"``) and the time taken.
    Disabled (``enabled=False``) it does nothing, for work shorter than a second.
    """

    def __init__(self, label: str, total: float | None = None, *, enabled: bool = True, console=None,
                 unit: str = ""):
        self._p = None
        self._unit = unit
        if not enabled:
            return
        from rich.console import Console  # local import: rich's display, loaded only by a command that shows one
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress,  # local import: as above
                                   SpinnerColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn)
        if console is not None:
            cols = [SpinnerColumn(), TextColumn("[bold]{task.description}"), BarColumn(bar_width=36),
                    MofNCompleteColumn() if unit == "samples" else TextColumn("{task.fields[detail]}"),
                    TimeElapsedColumn()]
        elif total is None:
            cols = [SpinnerColumn(), TextColumn(f"{label}: {{task.description}}"), TimeElapsedColumn()]
            label = "start"
        else:
            cols = [TextColumn(label), BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeRemainingColumn()]
        self._p = RichProgress(*cols, console=console or Console(file=sys.stderr), transient=console is None)
        self._task = self._p.add_task(label, total=total, detail="")

    def __enter__(self) -> "Progress":
        if self._p is not None:
            self._p.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None

    def update(self, done: float, total: float | None = None) -> None:
        if self._p is None:
            return
        kw: dict = {"completed": done}
        if total is not None:
            kw["total"] = total
        if self._unit == "s":
            kw["detail"] = f"{done:6.1f}/{(total if total is not None else (self._p.tasks[0].total or 0)):.1f} s"
        self._p.update(self._task, **kw)

    def say(self, text: str) -> None:
        """Show the current step (spinner)."""
        if self._p is not None:
            self._p.update(self._task, description=text)

    def finish(self) -> None:
        """Show the work as complete (a full bar) before the display stops."""
        if self._p is not None:
            task = self._p.tasks[0]
            self._p.update(self._task, total=task.total or 1, completed=task.total or 1)

    def echo(self, line: str) -> None:
        """Print below the display: it goes away first (end-of-run summaries)."""
        self.close()
        print(line)


class Display:
    """A command's front end of the pipeline's :class:`~ankle_ocp.app.pipeline.Controls`: a
    progress bar (:meth:`progress`, in the fraction done) or a spinner (:meth:`step`) started by the
    first report and gone before the next line is printed (:meth:`echo`), so that lines and bars of
    several stages follow each other (:meth:`callbacks`); ``warn`` lines go to stderr with the
    command's name."""

    def __init__(self, command: str, label: str | None = None):
        self.command, self.label = command, label or command
        self._bar: Progress | None = None

    def progress(self, done: float, total: float) -> None:
        if self._bar is None:
            self._bar = Progress(self.label, 1.0).__enter__()
        self._bar.update(done / total if total > 0 else 1.0)

    def step(self, text: str) -> None:
        if self._bar is None:
            self._bar = Progress(self.label).__enter__()
        self._bar.say(text)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def echo(self, line: str) -> None:
        self.close()
        print(line)
        sys.stdout.flush()

    def warn(self, line: str) -> None:
        self.close()
        print(f"ankle-ocp {self.command}: {line}", file=sys.stderr)

    def callbacks(self) -> dict:
        """The callbacks of a pipeline Controls: ``Controls(**display.callbacks())``."""
        return {"progress": self.progress, "step": self.step, "echo": self.echo, "warn": self.warn}

    def __enter__(self) -> "Display":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def add_db_option(p: argparse.ArgumentParser) -> None:
    """``--db URL``: the patient record (any SQLAlchemy URL, or an SQLite file path)."""
    p.add_argument("--db", metavar="URL", default=None,
                   help="the patient record: an SQLAlchemy URL (postgresql://user@host:5432/clinic for a clinic's "
                        "server) or an SQLite file (default $ANKLE_OCP_DB, else record.sqlite in the state folder "
                        "of 'ankle-ocp home')")


def add_patient_option(p: argparse.ArgumentParser, what: str) -> None:
    """``--patient ID`` (and ``--db URL``): the stage works for a patient of the record and registers ``what``."""
    p.add_argument("--patient", metavar="ID", default=None,
                   help=f"the patient's pseudonymous id in the record: checked before anything moves, and {what} "
                        "registered as the patient's visit (ankle-ocp patient add makes one)")
    add_db_option(p)


def patient_ref(args: argparse.Namespace):
    """``--patient``/``--db`` as the pipeline's :class:`~ankle_ocp.app.pipeline.PatientRef` (None without ``--patient``)."""
    from ankle_ocp.app.pipeline.records import PatientRef, RecordRef  # local import: the pipeline, only for a command that runs a stage
    if args.patient is None:
        if args.db is not None:
            raise BadInput("names the patient record: give the patient with --patient ID", where="--db")
        return None
    return PatientRef(args.patient, RecordRef(args.db))


def said_recorded(command: str, recorded) -> int:
    """A stage's registration as one line (stdout; a failure on stderr); the exit code it calls for."""
    if recorded is None:
        return 0
    if recorded.ok:
        print(recorded.line())
        return 0
    sys.stderr.write(f"ankle-ocp {command}: {recorded.line()}\n")
    return recorded.exit_code or 3


def rom_arg(text: str) -> Rom:
    """argparse type: ``DF,PF,INV,EV`` in degrees → :class:`~ankle_ocp.rom.Rom`."""
    try:
        return Rom.parse(text)
    except BadInput as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--rom: ")) from None


def date_arg(text: str) -> datetime.datetime:
    """argparse type: ``YYYY-MM-DD`` (or ``YYYY-MM-DDTHH:MM``), UTC unless it says otherwise."""
    try:
        d = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD (or YYYY-MM-DDTHH:MM), got {text!r}") from None
    return d if d.tzinfo else d.replace(tzinfo=datetime.timezone.utc)
