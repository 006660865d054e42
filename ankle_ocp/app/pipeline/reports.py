"""The report stage: one self-contained HTML page of a session folder (pictures embedded, offline).

With a ``patient`` the report is kept in the record: the folder is registered as the patient's
visit (what is new in it) with the report as the next version of the visit's ``report.html``."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ankle_ocp.app.pipeline.common import QUIET, Controls
from ankle_ocp.app.pipeline.records import PatientRef, Recorded, check_model_is_patients, register, with_record
from ankle_ocp.app.report import write_report
from ankle_ocp.app.session_folder import FILES
from ankle_ocp.errors import BadInput
from ankle_ocp.model import PatientModel


@dataclass(frozen=True)
class ReportRequest:
    folder: str | Path
    out: str | Path | None = None            #: FILE.html (None: the folder's report.html)
    force: bool = False
    controls: Controls = QUIET
    patient: PatientRef | None = None        #: keep the report in this patient's record


@dataclass(frozen=True)
class ReportResult:
    request: ReportRequest
    path: Path
    recorded: Recorded | None = None          #: with a patient: the report's registration (or why it failed)

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.path,)


def report(req: ReportRequest) -> ReportResult:
    if req.out is not None and Path(req.out).suffix.lower() not in (".html", ".htm"):
        raise BadInput("the report must be an .html file", file=str(req.out), where="--out")
    if req.patient is not None:                # refused before the report is written: another patient's folder
        model = Path(req.folder) / FILES["model"]
        with_record(req.patient, lambda rec: check_model_is_patients(rec.patient(req.patient.pid),
                                                                     PatientModel.load(model), str(model))
                    if model.is_file() else rec.patient(req.patient.pid))
    path = write_report(req.folder, req.out, force=req.force)
    recorded = None
    if req.patient is not None:
        recorded = register(req.patient, "the report", req.folder,
                            lambda rec: rec.register_session_folder(req.patient.pid, req.folder,
                                                                    files={FILES["report"]: path}))
    return ReportResult(req, path, recorded)
