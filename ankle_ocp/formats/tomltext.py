"""The one reader of the project's TOML files (RIG.toml, PROTOCOL.toml, STUDY.toml): the parsed
table, or :class:`~ankle_ocp.errors.BadInput` naming the file and what is wrong with it."""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from ankle_ocp.errors import BadInput


def read_toml(path: str | Path, kind: str) -> dict[str, Any]:
    """``path`` parsed; ``kind`` ("rig", "protocol", "study") names the file in the messages."""
    src = str(path)
    try:
        return parse_toml(Path(path).read_bytes(), src, kind)
    except FileNotFoundError:
        raise BadInput("no such file", file=src) from None
    except (IsADirectoryError, PermissionError) as exc:
        raise BadInput(f"cannot read {kind} file ({exc.__class__.__name__})", file=src) from None


def parse_toml(data: bytes, source: str, kind: str) -> dict[str, Any]:
    """The bytes of a TOML file (one kept in the patient record's store, say) parsed; ``source``
    names it in the messages."""
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise BadInput(f"cannot read {kind} file ({exc.__class__.__name__})", file=source) from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"not valid TOML ({exc})", file=source) from None
