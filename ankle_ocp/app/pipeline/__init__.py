"""The application's stages as one typed API: every front end (the command line, the demo, the
session, the study, the clinic console) calls these, never a second implementation.

Each stage is a function taking a frozen request and returning a result (the files written, the
figures, how it ended, typed), with the request's :class:`Controls` for a front end that follows
or stops it from another thread: :func:`home`, :func:`design`, :func:`acquire`, :func:`identify`,
:func:`session` (the designed stages in one folder), :func:`plan`, :func:`run`, :func:`report`,
:func:`rom` (the passive ROM measured on the rig; :func:`accept_rom`, a clinician's acceptance).
Requests are validated here, once; bad input is a :class:`~ankle_ocp.errors.BadInput` naming the
field (exit 2) before anything is written or moved. A motion that stops (a check, the rig, the
operator's stop request) is the result's ``outcome``; Ctrl-C propagates as KeyboardInterrupt.
A request's ``patient`` (:class:`PatientRef`) brings in the patient record: its guard before a
motion, its ROM for a plan, and the registration of what the stage made (the result's ``recorded``).
"""
from ankle_ocp.app.pipeline.acquisitions import AcquireRequest, AcquireResult, PathUnsafe, acquire, check_drivable
from ankle_ocp.app.pipeline.common import Controls, Outcome, RigSpec, connected
from ankle_ocp.app.pipeline.designs import DesignRequest, DesignResult, design
from ankle_ocp.app.pipeline.homing import HomeRequest, home
from ankle_ocp.app.pipeline.identifications import IdentifyRequest, IdentifyResult, identify
from ankle_ocp.app.pipeline.plans import PlanRequest, PlanResult, plan
from ankle_ocp.app.pipeline.records import PatientRef, RecordRef, Recorded
from ankle_ocp.app.pipeline.reports import ReportRequest, ReportResult, report
from ankle_ocp.app.pipeline.roms import RomRequest, RomResult, accept_rom, rom
from ankle_ocp.app.pipeline.runs import RunRequest, RunResult, run
from ankle_ocp.app.pipeline.sessions import (SessionPlan, SessionRequest, SessionResult, SessionStop, Stage,
                                            StageResult, TwoStage, session)

__all__ = ["AcquireRequest", "AcquireResult", "Controls", "DesignRequest", "DesignResult", "HomeRequest",
           "IdentifyRequest", "IdentifyResult", "Outcome", "PathUnsafe", "PatientRef", "PlanRequest", "PlanResult",
           "RecordRef", "Recorded", "ReportRequest", "ReportResult", "RigSpec", "RomRequest", "RomResult", "RunRequest",
           "RunResult", "SessionPlan", "SessionRequest", "SessionResult", "SessionStop", "Stage", "StageResult",
           "TwoStage", "accept_rom", "acquire", "check_drivable", "connected", "design", "home", "identify", "plan",
           "report", "rom", "run", "session"]
