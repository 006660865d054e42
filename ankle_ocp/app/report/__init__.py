"""The session report: one self-contained HTML file from a session folder.

``build_report(folder)`` → HTML text; ``write_report(folder, out, force)`` writes it (refusing to
overwrite without ``force``). Pictures are made in :mod:`ankle_ocp.app.report.figures`, the page in
:mod:`ankle_ocp.app.report.html`. ``ankle-ocp report FOLDER [--out FILE.html] [--force]`` calls these.
"""
from __future__ import annotations

import os
from pathlib import Path

from ankle_ocp.app.cliutil import output_path
from ankle_ocp.app.report.html import build_report as _build
from ankle_ocp.app.session_folder import FILES, SessionFolder


def build_report(folder) -> str:
    return _build(folder)


def write_report(folder, out: str | Path | None = None, force: bool = False) -> Path:
    """Write the report of ``folder`` to ``out`` (default FOLDER/report.html); return the path."""
    SessionFolder(folder).check_folder()  # before output_path, which would create a missing folder
    target = Path(out) if out is not None else Path(folder) / FILES["report"]
    target = output_path(target, force)
    text = build_report(folder)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, target)
    return target
