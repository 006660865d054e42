"""Run many independent tasks on a ``dask.distributed`` cluster and keep every finished row on disk.

A task is ``fn(*args)`` under a key of the caller's (e.g. patient, arm and seed). It must be pure
given its arguments, so the scheduler may run it on any worker, or twice: a worker lost mid-task
costs only that task, which the scheduler reruns elsewhere; an exception is retried (``retries``).
Each finished task's result is written at once to ``rows/<key>.json`` (write, fsync, rename), so
an interrupted run resumes with only the missing keys. Without ``scheduler`` a ``LocalCluster``
of ``workers`` single-threaded processes is started on this machine.
"""
from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path
from typing import Callable, Iterable

from ankle_ocp.app.cliutil import Progress
from ankle_ocp.errors import BadInput

#: attempts after a task raised (a lost worker is rescheduled by dask itself, up to its allowed-failures)
RETRIES = 2


def one_line(text: str, limit: int = 500) -> str:
    """A message as one table cell: whitespace runs (newlines too) collapsed, at most ``limit`` characters."""
    return " ".join(str(text).split())[:limit]


def write_row(rows_dir: Path, key: str, result: dict) -> None:
    """``rows_dir/key.json`` whole or not at all (a crash never leaves half a row)."""
    path = rows_dir / f"{key}.json"
    tmp = rows_dir / f".{key}.json.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(result, f, sort_keys=True, allow_nan=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(rows_dir, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_rows(rows_dir: Path, keys: Iterable[str]) -> dict[str, dict]:
    """The rows already written for these keys (a file that cannot be parsed is run again)."""
    out = {}
    for k in keys:
        p = rows_dir / f"{k}.json"
        if p.exists():
            try:
                out[k] = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
    return out


def open_client(workers: int = 2, scheduler: str | None = None, processes: bool = True):
    """A client of the cluster at ``scheduler`` (tcp://HOST:PORT), or of a new LocalCluster."""
    from distributed import Client, LocalCluster  # local import: dask is heavy (~1 s), only study/batch use it

    if scheduler:
        try:
            return Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise BadInput(f"cannot reach the Dask scheduler ({type(exc).__name__}: {exc})", where="--scheduler") from None
    with warnings.catch_warnings():   # "port 8787 in use" (another cluster's dashboard): no dashboard here anyway
        warnings.simplefilter("ignore", UserWarning)
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes, dashboard_address=None,
                               silence_logs=logging.ERROR)
    client = Client(cluster)
    client._owned_cluster = cluster      # closed with the client (close_client)
    return client


def close_client(client) -> None:
    cluster = getattr(client, "_owned_cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def run_tasks(fn: Callable[..., dict], jobs: list[tuple[str, tuple]], rows_dir: str | Path | None, *,
              client=None, workers: int = 2, scheduler: str | None = None, processes: bool = True,
              label: str = "tasks", failed: Callable[[str, tuple, BaseException], dict] | None = None,
              progress: bool = True) -> list[dict]:
    """``fn(*args)`` for every ``(key, args)`` of ``jobs`` not yet in ``rows_dir``; the results in job order.

    ``fn`` returns a JSON-serialisable dict. A task that still fails after its retries (or whose
    workers kept dying) gives ``failed(key, args, exc)`` in its place, not written to ``rows_dir``
    (a resumed run tries it again). ``rows_dir=None`` keeps nothing on disk (a plain parallel map).
    """
    keys = [k for k, _ in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    rows = Path(rows_dir) if rows_dir is not None else None
    if rows is not None:
        rows.mkdir(parents=True, exist_ok=True)
    done = read_rows(rows, keys) if rows is not None else {}
    todo = [(k, a) for k, a in jobs if k not in done]
    if todo:
        from distributed import as_completed  # local import: dask is heavy (~1 s), only study/batch use it

        own = client is None
        client = client or open_client(workers, scheduler, processes)
        try:
            futures = {client.submit(fn, *args, key=key, pure=True, retries=RETRIES): key for key, args in todo}
            args_of = dict(todo)
            with Progress(label, total=len(jobs), enabled=progress) as bar:
                bar.update(len(done))
                for fut in as_completed(futures):
                    key = futures[fut]
                    try:
                        res = fut.result()
                    except Exception as exc:  # noqa: BLE001  (one task's failure never stops the others)
                        if failed is None:
                            raise
                        res = failed(key, args_of[key], exc)
                    else:
                        if rows is not None:
                            write_row(rows, key, res)
                    fut.release()
                    done[key] = res
                    bar.update(len(done))
        finally:
            if own:
                close_client(client)
    return [done[k] for k in keys]


def add_options(p) -> None:
    """``--workers`` and ``--scheduler`` of the commands that run on the engine (study, identify --batch)."""
    p.add_argument("--workers", type=int, default=2,
                   help="worker processes of the local Dask cluster (default 2; ignored with --scheduler)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this Dask cluster instead (dask scheduler / dask worker, every worker in the same "
                        "locked environment)")


def check_workers(n: int) -> int:
    if not 1 <= n <= 512:
        raise BadInput(f"expected 1 to 512 worker processes, got {n}", where="--workers")
    return n
