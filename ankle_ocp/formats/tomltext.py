"""The one reader of the project's TOML files (RIG.toml, PROTOCOL.toml, STUDY.toml): the parsed
table, or :class:`~ankle_ocp.errors.BadInput` naming the file and what is wrong with it; and the
one writer (a protocol made for a patient's ROM)."""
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


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if isinstance(v, int) or not float(v).is_integer() else f"{v:.1f}"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"no TOML value for {type(v).__name__}")


def toml_text(data: dict[str, Any], comments: tuple[str, ...] = ()) -> str:
    """``data`` (scalars at the top, then tables of scalars, then arrays of such tables) as TOML text
    that :func:`read_toml` reads back equal; ``comments`` as ``#`` lines first."""
    lines = [f"# {c}" for c in comments]
    scalars = {k: v for k, v in data.items() if not isinstance(v, (dict, list))}
    lines += [f"{k} = {_value(v)}" for k, v in scalars.items()]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_value(vv)}" for kk, vv in v.items()]
    for k, v in data.items():
        if isinstance(v, list):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def write_toml(path: str | Path, data: dict[str, Any], comments: tuple[str, ...] = ()) -> Path:
    """Write :func:`toml_text` of ``data`` to ``path`` (a temporary name, then renamed over it)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(toml_text(data, comments), encoding="utf-8")
    tmp.replace(path)
    return path
