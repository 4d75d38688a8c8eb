"""fr.distributed on a real local Ray cluster (a head and two worker nodes, processes on this
machine): 8 jobs, one worker process killed mid-run; every job ends exactly once, with outputs
byte-identical to a single-process `fr batch` run."""

import json
import os
import signal
import threading
import time

import pytest

from conftest import SRC, SRC_LM, TGT, run_fr, stable

import ray  # noqa: E402
from ray.cluster_utils import Cluster  # noqa: E402

import fr.distributed  # noqa: E402

N = 8


def manifest(tmp_path):
    m = tmp_path / "jobs.jsonl"
    lines = [json.dumps({"id": f"job{i:02d}", "src": str(SRC), "tgt": str(TGT), "src_landmarks": str(SRC_LM)}) for i in range(N)]
    m.write_text("\n".join(lines) + "\n")
    return m


def files(d):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file() and not p.name.startswith("batch"))


def test_a_killed_worker_is_retried_and_every_job_ends_once_as_fr_batch_writes_it(tmp_path):
    m = manifest(tmp_path)
    single = tmp_path / "single"
    run_fr("batch", "--quiet", "--manifest", str(m), "--out", str(single), "--jobs", "1")
    pids = tmp_path / "pids"
    pids.mkdir()
    os.environ["FR_TASK_PID_DIR"] = str(pids)
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        for _ in range(2):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        out = tmp_path / "ray"
        result = {}
        t = threading.Thread(target=lambda: result.update(fr.distributed.run(m, out, progress=False)), daemon=True)
        t.start()
        killed = kill_one_running_task(pids, timeout=120)
        t.join(timeout=300)
        assert not t.is_alive(), "the Ray batch did not finish in 300 s"
    finally:
        ray.shutdown()
        cluster.shutdown()
        os.environ.pop("FR_TASK_PID_DIR", None)
    recs = [json.loads(l) for l in (out / "batch.jsonl").read_text().splitlines()]
    assert sorted(r["id"] for r in recs) == [f"job{i:02d}" for i in range(N)], "every job recorded exactly once"
    assert all(r["status"] == "ok" for r in recs), recs
    assert result["ok"] == N and result["failed"] == 0
    tries = [p for p in pids.iterdir() if p.name.startswith(killed + ".")]
    assert len(tries) >= 2, f"the killed job {killed} was not run again: {tries}"
    assert files(out) == files(single)
    for f in files(single):
        a, b = (single / f).read_bytes(), (out / f).read_bytes()
        if f.endswith("report.json"):
            assert stable(json.loads(a)) == stable(json.loads(b)), f
        else:
            assert a == b, f"{f} differs from the single-process fr batch run"


def kill_one_running_task(pids, timeout):
    """SIGKILLs the worker process of the first task that starts; returns its job id."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        started = sorted(pids.iterdir())
        if started:
            time.sleep(0.3)  # mid-job
            job, pid, _ = started[0].name.split(".")
            os.kill(int(pid), signal.SIGKILL)
            return job
        time.sleep(0.05)
    raise AssertionError("no task started")
