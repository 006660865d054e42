"""Issue #18: a fuzz test over every reader. Random byte mutations of valid files and random field
values (seeded, deterministic; thousands of cases in a few seconds): each case either loads or
raises the project's bad-input error (:class:`ankle_ocp.errors.BadInput`, exit 2), never
anything else (no traceback can reach a clinician); and no message, nor a warning of a session
that loads, shows Python's spelling of a value or an object (None, nan, True, a repr)."""
from __future__ import annotations

import copy
import json
import math
import os
import random
import re
import shutil
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ankle_ocp.errors import BadInput
from ankle_ocp.formats.pattern import paper_pattern, read_pattern_csv, write_pattern_csv
from ankle_ocp.formats.plan import read_plan
from ankle_ocp.formats.runlog import RunLogWriter, read_run_log
from ankle_ocp.formats.session import read_session
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import DEFAULT_POSITIONS, PatientModel
from ankle_ocp.simulate import simulate_session
from ankle_ocp.formats.session import write_session
from trajectories.protocol import Protocol

ROOT = Path(__file__).resolve().parents[2]
CASES = 700          # per reader: bytes and values together
TOKENS = ["", " ", "nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "0", "-0", "99999999999999999999999",
          "abc", "1,2", '"', "#", ";", "\x00", "\u00e9", "psi_deg", "1e", "--1", "0x10", "True", "[]", "{}"]
VALUES = [None, True, False, 0, -1, 1, 10 ** 30, -(10 ** 30), 1e308, -1e308, float("nan"), float("inf"), 0.5,
          "", "x", "dfpf", [], [1], [1, 2], [1, 2, 3], [[1, 2], [3, 4]], [[-1, 1], [-1, 1]], {}, {"a": 1},
          [None, None], ["a", "b"], 1e-9, 1e9]


def _mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        k = rng.randrange(len(b) + 1) if b else 0
        if op == 0 and b:                                   # flip a byte
            b[min(k, len(b) - 1)] = rng.randrange(256)
        elif op == 1:                                       # insert a byte
            b.insert(k, rng.choice(b",;#\n\r\t\x00\"'0123456789.-e=[]{}") if rng.random() < 0.7 else rng.randrange(256))
        elif op == 2 and b:                                 # delete a range
            del b[k:k + rng.randint(1, 40)]
        elif op == 3:                                       # truncate (a crash mid-write)
            b = b[:k]
        elif op == 4 and b:                                 # duplicate a line
            lines = bytes(b).split(b"\n")
            i = rng.randrange(len(lines))
            lines.insert(i, lines[i])
            b = bytearray(b"\n".join(lines))
        elif op == 5:                                       # a token where a number was
            text = bytes(b).decode("utf-8", errors="replace")
            cells = text.split(",")
            i = rng.randrange(len(cells))
            tail = "\n" if cells[i].endswith("\n") else ""
            cells[i] = rng.choice(TOKENS) + tail
            b = bytearray(",".join(cells).encode("utf-8", errors="replace"))
        else:                                               # another encoding
            enc = rng.choice(["utf-16", "latin-1", "utf-8-sig"])
            b = bytearray(bytes(b).decode("utf-8", errors="replace").encode(enc, errors="replace"))
    return bytes(b)


def _mutate_value(rng: random.Random, d):
    """``d`` (a JSON/TOML tree) with one random field set to a random value, or deleted, or added."""
    d = copy.deepcopy(d)
    paths = []

    def walk(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                paths.append(path + [k])
                walk(v, path + [k])
        elif isinstance(node, list):
            for i, v in enumerate(node):
                paths.append(path + [i])
                walk(v, path + [i])

    walk(d, [])
    if not paths:
        return rng.choice(VALUES)
    path = rng.choice(paths)
    parent = d
    for p in path[:-1]:
        parent = parent[p]
    r = rng.random()
    if r < 0.15 and isinstance(parent, dict):
        del parent[path[-1]]
    elif r < 0.25 and isinstance(parent, dict):
        parent[rng.choice(["extra", "x", "reps", "kind"])] = rng.choice(VALUES)
    else:
        old = parent[path[-1]]
        if isinstance(old, (int, float)) and not isinstance(old, bool) and rng.random() < 0.5:
            parent[path[-1]] = old * rng.choice([-1, 0, 1e-9, 10, 1e6, 1e12]) + rng.choice([0, 0.5, -1])
        else:
            parent[path[-1]] = rng.choice(VALUES)
    return d


def _toml(d) -> str:
    """A small TOML writer for the fuzzed trees (tables, arrays of tables, scalars, arrays)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v if x is not None) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(str(k))} = {val(x)}" for k, x in v.items() if x is not None) + "}"
        return '""'

    out, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((f"[{k}]", v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.extend((f"[[{k}]]", x) for x in v)
        elif v is not None:
            out.append(f"{json.dumps(str(k))} = {val(v)}")
    for head, t in tables:
        out.append(head)
        out.extend(f"{json.dumps(str(k))} = {val(x)}" for k, x in t.items() if x is not None)
    return "\n".join(out) + "\n"


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    d = tmp_path_factory.mktemp("seeds")
    s, _ = simulate_session(PatientModel(10, 79, 42, 22, positions=DEFAULT_POSITIONS), paper_pattern(), positions=True)
    files = {}
    write_session(s, d / "session.csv", comments=["rig_id: sim", "acquired by ankle-ocp acquire on sim"])
    files["session"] = d / "session.csv"
    write_pattern_csv(d / "pattern.csv", np.array([[5.0, 5.0], [-5, 5], [5, -5]]), np.array([1.0, 2, 3]), ["x"])
    files["pattern"] = d / "pattern.csv"
    n = 100
    t = np.arange(n) * 0.01
    bump = np.zeros(n)
    bump[4:-4] = 0.01 * np.sin(np.linspace(0, np.pi, n - 8)) ** 4
    rows = ["t_s,psi_deg,theta_deg,phi_deg,alpha_deg,beta_deg,segment"]
    rows += [f"{t[k]:.4f},{bump[k]:.6f},0,0,{bump[k]:.6f},0,{'rest' if bump[k] == 0 else 'dfpf[1]:rep1'}"
             for k in range(n)]
    (d / "plan.csv").write_text("\n".join(rows) + "\n")
    read_plan(d / "plan.csv", RigLimits())                     # the seed itself is valid
    files["plan"] = d / "plan.csv"
    w = RunLogWriter(d / "log.csv", ["ankle-ocp run log"])
    for k in range(20):
        w.row({"t_s": k * 0.01, "psi_cmd_deg": 0.1 * k, "theta_cmd_deg": 0.0, "psi_deg": 0.1 * k, "theta_deg": 0.0,
               "phi_deg": 0.0, "fault": 0, "phase": "plan", "segment": "dfpf[1]", "enabled": 1})
    w.close()
    files["run log"] = d / "log.csv"
    PatientModel(10, 79, 42, 22, positions=DEFAULT_POSITIONS).save(d / "model.json")
    files["model"] = d / "model.json"
    files["protocol"] = ROOT / "trajectories" / "default_protocol.toml"
    files["rig"] = ROOT / "examples" / "rig.toml"
    return files


READERS = {
    "session": read_session,
    "pattern": read_pattern_csv,
    "plan": lambda p: read_plan(p, RigLimits()),
    "run log": read_run_log,
    "model": PatientModel.load,
    "protocol": Protocol.load,
    "rig": RigLimits.load,
}
TREES = {"model": json.dumps, "protocol": _toml, "rig": _toml}
#: Python's own spelling of a value or an object; what the file said is quoted ('...') and left out
LEAKS = re.compile(r"\bNone\b|\bnan\b|\binf\b|\bTrue\b|\bFalse\b|object at 0x|Traceback|array\(|np\.float|float64\(|<class ")


def leaked(message: str) -> str | None:
    """The Python repr a user-facing message shows, if any (quoted text, the file's own, aside)."""
    m = LEAKS.search(re.sub(r"'[^']*'", "''", message))
    return m.group(0) if m else None


def _warnings(kind: str, loaded) -> list[str]:
    """What a session that loads says to its user: the reader's warnings and the completeness ones."""
    return loaded.warnings + loaded.header.completeness(loaded.n) if kind == "session" else []


@pytest.mark.parametrize("kind", list(READERS))
def test_reader_loads_or_says_bad_input(seeds, tmp_path, kind):
    rng = random.Random(f"issue-18-{kind}")
    reader = READERS[kind]
    seed = seeds[kind].read_bytes()
    reader(seeds[kind])                                          # the seed loads
    shm = Path("/dev/shm")                                       # opening files there is ~20x faster than /tmp
    where = Path(tempfile.mkdtemp(dir=shm)) if shm.is_dir() and os.access(shm, os.W_OK) else tmp_path
    target = where / seeds[kind].name
    tree = (json.loads(seed) if kind == "model" else tomllib.loads(seed.decode())) if kind in TREES else None
    loaded = bad = 0
    for case in range(CASES):
        if tree is not None and case % 2:
            data = TREES[kind](_mutate_value(rng, tree)).encode()
        elif tree is None and case % 3 == 1:
            # random field values in one row of a CSV
            lines = seed.decode().splitlines()
            body = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")][1:]
            i = rng.choice(body)
            cells = lines[i].split(",")
            cells[rng.randrange(len(cells))] = rng.choice(TOKENS + ["1e9", "-1e9", "360", "-90", "1440", "0.01"])
            lines[i] = ",".join(cells)
            data = ("\n".join(lines) + "\n").encode()
        else:
            data = _mutate_bytes(rng, seed)
        target.write_bytes(data)
        try:
            got = reader(target)
            loaded += 1
            for w in _warnings(kind, got):
                assert not leaked(w), (kind, case, data[:200], w)
        except BadInput as exc:
            bad += 1
            msg = str(exc)
            assert "\n" not in msg.strip() and msg, (kind, case, data[:200], msg)
            assert not leaked(msg), (kind, case, data[:200], msg)
        except Exception as exc:                                 # pragma: no cover - the test's point
            pytest.fail(f"{kind} case {case}: {type(exc).__name__}: {exc}\n{data[:400]!r}")
    if where != tmp_path:
        shutil.rmtree(where, ignore_errors=True)
    assert loaded > 0 and bad > 0, (loaded, bad)


def _outcome(path: Path):
    try:
        s = read_session(path)
    except BadInput as exc:
        return ("bad", str(exc).replace(str(path.parent), "")), []
    return ("ok", s.psi_deg.tolist(), s.theta_deg.tolist(), s.phi_deg.tolist(),
            None if s.heel_mm is None else s.heel_mm.tolist(), None if s.t_s is None else s.t_s.tolist(),
            s.comments, list(s.line_numbers)), s.warnings


def test_session_array_path_reads_as_the_row_path(seeds, tmp_path):
    """A plain session is parsed as one array; with a form feed after its last line (a line break
    for Python, a blank line here) it is read row by row. On mutated sessions both give the same
    samples, comments and line numbers, or the same one-line message (the row path names the row
    and field)."""
    rng = random.Random("session-array-path")
    seed = seeds["session"].read_bytes()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    fast, slow = tmp_path / "a" / "s.csv", tmp_path / "b" / "s.csv"
    compared = loaded = 0
    for case in range(400):
        data = _mutate_bytes(rng, seed) if case % 2 else seed.replace(b"\n", b"\n# a comment\n", rng.randrange(3))
        if not data.endswith(b"\n"):
            data += b"\n"
        fast.write_bytes(data)
        slow.write_bytes(data + b"\x0c\n")
        a, _ = _outcome(fast)
        b, _ = _outcome(slow)
        compared += 1
        loaded += a[0] == "ok"
        assert a == b, (case, data[:300])
    assert compared > 300 and loaded > 20, (compared, loaded)


def test_a_plain_csv_from_another_tool_is_not_called_incomplete(tmp_path):
    """A three-column CSV with no '#' lines (another tool's export) says nothing about completeness;
    one of ankle-ocp's own without its '# complete:' line does, and a wrong count is named."""
    s, _ = simulate_session(PatientModel(10, 79, 42, 22), paper_pattern())
    rows = "\n".join(f"{a:.6f},{b:.6f},{c:.6f}" for a, b, c in zip(s.psi_deg, s.theta_deg, s.phi_deg))
    plain = tmp_path / "other.csv"
    plain.write_text("psi_deg,theta_deg,phi_deg\n" + rows + "\n")
    got = read_session(plain)
    assert got.n == 16 and got.header.completeness(got.n) == []
    ours = tmp_path / "ours.csv"
    ours.write_text("# acquired by ankle-ocp acquire on sim\npsi_deg,theta_deg,phi_deg\n" + rows + "\n")
    assert ["no '# complete: N samples' line" in w for w in read_session(ours).header.completeness(16)] == [True]
    ours.write_text("# acquired by ankle-ocp acquire on sim\npsi_deg,theta_deg,phi_deg\n" + rows + "\n# complete: 17 samples\n")
    assert read_session(ours).header.completeness(16) == ["'# complete: 17 samples' but 16 rows were read"]
