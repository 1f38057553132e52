"""Fleet benchmark: job throughput with 1, 2 and 4 `levee worker` processes sharing one
PostgreSQL with an API node (`levee serve --workers 0`), for short jobs (the tiny levee of
tests/data), and the claim latency (submission to start): for the batch (which waits in the
queue behind the running jobs) and for single jobs submitted to idle workers.

    python3 tests/bench/fleet.py [--levee target/release/levee] [--jobs 24] [--workers 1 2 4]
        [--pg postgres://postgres@127.0.0.1:5432/test]

Needs only the standard library and `psql` (to make and drop a database per run).
"""

import argparse
import datetime
import json
import socket
import statistics
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(method, url, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read() or b"null")


def ts(s):
    return datetime.datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()


def psql(pg, sql):
    subprocess.run(["psql", pg, "-q", "-c", sql], check=True, capture_output=True)


def run(levee, pg_base, k, jobs, scenario):
    name = f"levee_fleet_bench_{k}_{int(time.time())}"
    psql(f"{pg_base}/test", f"CREATE DATABASE {name}")
    url = f"{pg_base}/{name}"
    procs = []
    try:
        with tempfile.TemporaryDirectory() as d:
            port = free_port()
            base = f"http://127.0.0.1:{port}"
            procs.append(subprocess.Popen(
                [levee, "serve", "--workers", "0", "--database", url, "--data-dir", d, "--bind", f"127.0.0.1:{port}"],
                stderr=subprocess.DEVNULL))
            while True:
                try:
                    http("GET", base + "/readyz")
                    break
                except Exception:
                    time.sleep(0.05)
            for _ in range(k):
                procs.append(subprocess.Popen(
                    [levee, "worker", "--database", url, "--data-dir", d], stderr=subprocess.DEVNULL))
            time.sleep(1.0)  # the workers connect and listen
            ids = [http("POST", base + "/processes/levee-failure/execution", {"inputs": {"scenario": scenario}})["jobID"]
                   for _ in range(jobs)]
            while True:
                st = [http("GET", f"{base}/jobs/{i}") for i in ids]
                if all(s["status"] in ("successful", "failed") for s in st):
                    break
                time.sleep(0.2)
            assert all(s["status"] == "successful" for s in st), [s["status"] for s in st]
            created = [ts(s["created"]) for s in st]
            started = [ts(s["started"]) for s in st]
            finished = [ts(s["finished"]) for s in st]
            span = max(finished) - min(created)
            waits = sorted(b - a for a, b in zip(created, started))
            # single jobs to idle workers
            idle = []
            for _ in range(5):
                time.sleep(0.5)
                i = http("POST", base + "/processes/levee-failure/execution", {"inputs": {"scenario": scenario}})["jobID"]
                while (s := http("GET", f"{base}/jobs/{i}"))["status"] not in ("successful", "failed"):
                    time.sleep(0.05)
                idle.append(ts(s["started"]) - ts(s["created"]))
            return {
                "workers": k,
                "jobs": jobs,
                "span_s": round(span, 2),
                "jobs_per_min": round(60 * jobs / span, 1),
                "mean_job_run_s": round(statistics.mean(f - s for s, f in zip(started, finished)), 2),
                "batch_claim_wait_s": {"p50": round(waits[len(waits) // 2], 3), "max": round(waits[-1], 3)},
                "idle_claim_latency_ms": {"median": round(1e3 * statistics.median(idle), 1), "max": round(1e3 * max(idle), 1)},
            }
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        psql(f"{pg_base}/test", f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--levee", default=str(ROOT / "target" / "release" / "levee"))
    ap.add_argument("--jobs", type=int, default=24)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--pg", default="postgres://postgres@127.0.0.1:5432")
    a = ap.parse_args()
    scenario = json.loads((ROOT / "tests" / "data" / "tiny-levee.json").read_text())
    for k in a.workers:
        print(json.dumps(run(a.levee, a.pg, k, a.jobs, scenario)), flush=True)


if __name__ == "__main__":
    main()
