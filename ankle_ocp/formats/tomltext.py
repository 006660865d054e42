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
        return tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise BadInput("no such file", file=src) from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise BadInput(f"cannot read {kind} file ({exc.__class__.__name__})", file=src) from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"not valid TOML ({exc})", file=src) from None
