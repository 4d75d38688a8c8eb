"""Registration batches on a Ray cluster.

:func:`run` runs the jobs of an ``fr batch`` manifest as Ray tasks, one task a job, each calling
the binding (the same code as ``fr batch``), so every job's folder ``OUT/<id>/`` is exactly what
``fr register`` writes. ``OUT`` must be on a filesystem every node sees. A task whose worker
process or node is lost is retried by Ray (``max_retries``); outputs are written atomically and
are deterministic, so a retried job writes the same bytes. The driver records each job once, as
it ends, in ``OUT/batch.jsonl`` (the same records as ``fr batch``) and writes
``OUT/batch_report.json``. Jobs whose outputs exist for the same inputs are skipped.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any, Optional

from . import _fr

__all__ = ["run"]


def _job(manifest: str, job_id: str, out: str, threads: int) -> str:
    """One Ray task: one job (its record as JSON text) on ``threads`` threads (set before the
    worker's first job starts its thread pool). ``FR_TASK_PID_DIR`` (tests) names a folder where
    the task notes its worker's process id while it runs."""
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))
    pid_dir = os.environ.get("FR_TASK_PID_DIR")
    if pid_dir:
        with open(os.path.join(pid_dir, f"{job_id}.{os.getpid()}.pid"), "w") as f:
            f.write(str(os.getpid()))
    return _fr.run_batch_job(manifest, job_id, out)


def run(
    manifest: "str | os.PathLike[str]",
    out: "str | os.PathLike[str]",
    address: Optional[str] = None,
    *,
    max_retries: int = 3,
    num_cpus: float = 1,
    progress: bool = True,
    runtime_env: Optional[dict] = None,
) -> dict:
    """Runs every job of ``manifest`` (CSV or JSONL, as ``fr batch``) on Ray into ``out``.

    Args:
        manifest: the manifest; its paths are resolved against its folder (on every node).
        out: the output folder, on storage every node sees.
        address: a Ray cluster address (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``);
            None: the cluster this process is connected to, else a local one.
        max_retries: retries of a task whose worker died (Ray's task retries).
        num_cpus: CPUs a job reserves (its registration uses that many threads).
        progress: one line per finished job on stderr.

    Returns:
        The batch report (also written to ``OUT/batch_report.json``): counts, seconds, jobs/min
        and every record. A failing job never stops the others.
    """
    import ray

    t0 = time.time()
    manifest = os.path.abspath(os.fspath(manifest))
    out = os.path.abspath(os.fspath(out))
    jobs = _fr.read_manifest(manifest)
    os.makedirs(out, exist_ok=True)
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
    task = ray.remote(max_retries=max_retries, num_cpus=num_cpus)(_job)
    threads = max(1, int(num_cpus))
    pending = {task.remote(manifest, job_id, out, threads): job_id for job_id, _ in jobs}
    records = []
    with open(os.path.join(out, "batch.jsonl"), "w") as log:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                job_id = pending.pop(ref)
                try:
                    rec = json.loads(ray.get(ref))
                except Exception as e:  # the task failed past its retries
                    rec = {"id": job_id, "status": "failed", "seconds": 0.0, "error": {"kind": "runtime", "message": f"Ray task failed: {type(e).__name__}: {e}".splitlines()[0]}}
                log.write(json.dumps(rec, separators=(",", ":")) + "\n")
                log.flush()
                records.append(rec)
                if progress:
                    why = f": {rec['error']['message']}" if rec.get("error") else ""
                    print(f"fr batch (ray): [{len(records)}/{len(jobs)}] {rec['id']} {rec['status']} ({rec['seconds']:.1f} s){why}", file=sys.stderr)
    return _report(manifest, out, jobs, records, t0)


def _report(manifest: str, out: str, jobs: list, records: list, t0: float) -> dict:
    count = lambda s: sum(1 for r in records if r["status"] == s)
    total = time.time() - t0
    ran = count("ok") + count("failed")
    report = {
        "tool": "fr",
        "command": "batch",
        "version": _fr.VERSION,
        "arguments": sys.argv[1:],
        "engine": "ray",
        "manifest": manifest,
        "jobs": len(jobs),
        "ok": count("ok"),
        "failed": count("failed"),
        "skipped": count("skipped"),
        "total_seconds": total,
        "jobs_per_minute": ran * 60.0 / max(total, 1e-9),
        "records": records,
    }
    tmp = os.path.join(out, f".batch_report.json.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(report, f, indent=2)
        f.write("\n")
    os.replace(tmp, os.path.join(out, "batch_report.json"))
    return report
