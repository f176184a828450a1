"""Run a manifest's (sequence, method) tasks on Ray and collect one table.

Local by default (``ray.init`` on this machine's cores, or ``num_cpus``); ``address``
joins an existing cluster (``ray start --head`` there; every node needs this package and
the manifest's paths).  Each task is :func:`vggt_align.batch.task.run_task` with
``num_cpus=cpus_per_task``; a task that raises or whose worker dies is one failed row, the
others go on.  Finished tasks (their ``result.json`` says ``ok``) are not run again, so a
batch resumes where it stopped.  Writes ``results.csv``, ``results.md`` and ``results.json``
into ``out``.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
from pathlib import Path

from tqdm import tqdm

from chunk_adapters.io.atomic import atomic_write_json, atomic_write_text
from vggt_align.batch.manifest import Manifest, read_manifest
from vggt_align.batch.table import to_csv, to_markdown
from vggt_align.batch.task import finished_record, run_task

log = logging.getLogger(__name__)

__all__ = ["run_batch", "BatchResult", "check_address", "CONNECT_TIMEOUT"]

_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class BatchResult(list):
    """The records (one per task, manifest order); :attr:`failed` and :attr:`skipped` count them."""

    @property
    def failed(self) -> list[dict]:
        return [r for r in self if r.get("status") != "ok"]

    @property
    def skipped(self) -> list[dict]:
        return [r for r in self if r.get("skipped")]


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RuntimeError("vggt-align batch runs its tasks on Ray, which is not installed: "
                           "pip install '.[batch]' (from a checkout of this repository)") from None
    return ray


#: seconds a cluster address has to accept a connection (``--connect-timeout``)
CONNECT_TIMEOUT = 20.0


def check_address(address: str, timeout: float = CONNECT_TIMEOUT) -> None:
    """Fail fast on a Ray address nothing answers at: ``host:port`` or ``ray://host:port`` must
    accept a TCP connection within ``timeout`` seconds (``ray.init`` itself retries for minutes
    with only warnings).  ``auto`` and an address without a port are left to Ray.

    :raises RuntimeError: naming the address and what the connection said.
    """
    from urllib.parse import urlsplit

    rest = address.split("://", 1)[1] if "://" in address else address
    try:
        where = urlsplit("//" + rest)
        host, port = where.hostname, where.port
    except ValueError as exc:
        raise RuntimeError(f"--address {address}: not a Ray address (host:port, ray://host:port or auto): "
                           f"{exc}") from None
    if not host or port is None:
        return
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        why = "no answer" if isinstance(exc, socket.timeout) else (exc.strerror or type(exc).__name__)
        raise RuntimeError(f"--address {address}: no Ray cluster reachable at {host}:{port} ({why} within "
                           f"{timeout:g} s); start one there with 'ray start --head --port={port}', or check the "
                           f"host and port") from None


def run_batch(manifest: Manifest | str | os.PathLike, out: str | os.PathLike, address: str | None = None,
              num_cpus: int | None = None, cpus_per_task: float = 1.0, plots: bool = True,
              force: bool = False, connect_timeout: float = CONNECT_TIMEOUT) -> BatchResult:
    """Run every (sequence, method) of ``manifest`` as a Ray task; write the tables into ``out``.

    :param address: an existing Ray cluster (``ray://host:10001`` or ``host:6379``); None
        starts a local one for the call (and shuts it down after).
    :param num_cpus: CPUs of the local Ray (None: all of this machine's).
    :param cpus_per_task: Ray CPUs each task takes (realign itself uses one core and a
        read-ahead thread).
    :param force: rerun tasks that finished before.
    :param connect_timeout: seconds ``address`` has to accept a connection (:func:`check_address`).
    :raises ManifestError: a bad manifest.  :raises RuntimeError: Ray is not installed.
    """
    manifest = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = manifest.tasks()
    records: list[dict | None] = [None] * len(tasks)
    todo = []
    for k, (job, method) in enumerate(tasks):
        done = None if force else finished_record(out, job, method)
        if done is not None:
            records[k] = {**done, "skipped": True}
        else:
            todo.append(k)
    log.info("batch %s: %d tasks, %d finished before, %d to run", manifest.path, len(tasks), len(tasks) - len(todo),
             len(todo))
    if todo:
        ray = _import_ray()
        for var in _BLAS_ENV:  # local workers inherit it: one BLAS thread per task, no oversubscription
            os.environ.setdefault(var, "1")
        started = not ray.is_initialized()
        if started and address:
            check_address(address, connect_timeout)
        if started:
            kw = {"address": address} if address else {"num_cpus": num_cpus}
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
        try:
            remote = ray.remote(num_cpus=cpus_per_task, max_retries=0)(run_task)
            refs = {remote.remote(tasks[k][0], tasks[k][1], str(out.resolve()), plots, force): k for k in todo}
            pending = list(refs)
            with tqdm(total=len(pending), unit="task", desc="batch", disable=not sys.stderr.isatty()) as bar:
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1)
                    k = refs[ready[0]]
                    job, method = tasks[k]
                    try:
                        records[k] = ray.get(ready[0])
                    except Exception as exc:  # noqa: BLE001 - a worker that died: one failed row
                        records[k] = {"sequence": job.name, "method": method, "status": "failed",
                                      "error": f"{type(exc).__name__}: {exc}".splitlines()[0], "skipped": False}
                    bar.update(1)
        finally:
            if started:
                ray.shutdown()
    result = BatchResult(r for r in records if r is not None)
    atomic_write_text(out / "results.csv", to_csv(result))
    atomic_write_text(out / "results.md", to_markdown(result) + "\n")
    atomic_write_json(out / "results.json", {"manifest": str(manifest.path), "records": list(result)})
    for r in result.failed:
        log.warning("batch: %s / %s failed: %s", r["sequence"], r["method"], r.get("error"))
    return result
