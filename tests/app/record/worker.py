"""A registering process for the record's reliability tests:
``python -m tests.app.record.worker URL STORE PID FOLDER...`` registers each folder as a visit of PID,
printing ``ready`` once the record is open and ``done N`` after each registration."""
from __future__ import annotations

import sys

from ankle_ocp.app.record import open_record


def main(argv: list[str]) -> int:
    url, store, pid, *folders = argv
    rec = open_record(url, store=store)
    print("ready", flush=True)
    for k, f in enumerate(folders):
        rec.register_session_folder(pid, f)
        print(f"done {k}", flush=True)
    rec.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
