"""The report stage: one self-contained HTML page of a session folder (pictures embedded, offline)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ankle_ocp.app.pipeline.common import QUIET, Controls
from ankle_ocp.app.report import write_report
from ankle_ocp.errors import BadInput


@dataclass(frozen=True)
class ReportRequest:
    folder: str | Path
    out: str | Path | None = None            #: FILE.html (None: the folder's report.html)
    force: bool = False
    controls: Controls = QUIET


@dataclass(frozen=True)
class ReportResult:
    request: ReportRequest
    path: Path

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.path,)


def report(req: ReportRequest) -> ReportResult:
    if req.out is not None and Path(req.out).suffix.lower() not in (".html", ".htm"):
        raise BadInput("the report must be an .html file", file=str(req.out), where="--out")
    return ReportResult(req, write_report(req.folder, req.out, force=req.force))
