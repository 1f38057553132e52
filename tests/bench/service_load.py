"""Load benchmark of the service: while one simulation runs, 200 WebSocket subscribers
follow it and 1,000 jobs are submitted; reports the p50/p99 latency of GET /jobs/{id}, whether
every subscriber that was not told it lagged received every frame, the peak memory of the
server and of the simulation's child process, and the simulation's wall time against the same
job run alone.

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install requests websockets
    /tmp/venv/bin/python tests/bench/service_load.py [--levee target/release/levee]
"""

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import requests
import websockets

ROOT = Path(__file__).resolve().parents[2]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kb(pid):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def children(pid):
    """The child processes of pid (the simulations' `levee job-exec`)."""
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            out += [int(c) for c in open(f"/proc/{pid}/task/{tid}/children").read().split()]
    except OSError:
        pass
    return out


def start(levee, data):
    port = free_port()
    p = subprocess.Popen(
        [levee, "serve", "--bind", f"127.0.0.1:{port}", "--data-dir", data, "--workers", "1",
         "--max-queued", "100000"],
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    while True:
        try:
            requests.get(base + "/healthz", timeout=1)
            return p, base
        except requests.ConnectionError:
            time.sleep(0.05)


def submit(base, scenario):
    r = requests.post(base + "/processes/levee-failure/execution", json={"inputs": {"scenario": scenario}})
    assert r.status_code == 201, r.text
    return r.json()["jobID"]


def wait(base, job):
    while True:
        s = requests.get(f"{base}/jobs/{job}").json()
        if s["status"] in ("successful", "failed", "dismissed"):
            return s
        time.sleep(0.25)


def run_time(base, job):
    res = requests.get(f"{base}/jobs/{job}/results").json()
    return res["summary"]["wall_time_s"]


async def subscriber(url, out):
    frames, lagged = 0, 0
    async with websockets.connect(url, max_size=None, ping_interval=None) as ws:
        async for m in ws:
            f = json.loads(m)
            if f["type"] == "lagged":
                lagged += f["missed"]
            elif f["type"] in ("probe", "event", "particles"):
                frames += 1
    out.append((frames, lagged))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--levee", default=str(ROOT / "target" / "release" / "levee"))
    ap.add_argument("--subscribers", type=int, default=200)
    ap.add_argument("--submissions", type=int, default=1000)
    ap.add_argument("--preset", default="quick-levee")
    a = ap.parse_args()
    scenario = json.loads(subprocess.run([a.levee, "preset", a.preset], capture_output=True, text=True, check=True).stdout)
    tiny = json.loads((ROOT / "tests" / "data" / "tiny-levee.json").read_text())
    with tempfile.TemporaryDirectory() as d:
        # alone
        proc, base = start(a.levee, d + "/alone")
        job = submit(base, scenario)
        wait(base, job)
        alone = run_time(base, job)
        proc.terminate()
        proc.wait()
        # under load
        proc, base = start(a.levee, d + "/load")
        job = submit(base, scenario)
        while requests.get(f"{base}/jobs/{job}").json()["status"] != "running":
            time.sleep(0.05)
        results = []
        url = base.replace("http://", "ws://") + f"/jobs/{job}/stream"
        async def all_subscribers():
            await asyncio.gather(*[subscriber(url, results) for _ in range(a.subscribers)])

        subs = threading.Thread(target=lambda: asyncio.run(all_subscribers()))
        subs.start()
        peak = [0, 0]
        stop = threading.Event()

        def watch():
            while not stop.is_set():
                peak[0] = max(peak[0], rss_kb(proc.pid))
                peak[1] = max(peak[1], sum(rss_kb(c) for c in children(proc.pid)))
                time.sleep(0.2)

        threading.Thread(target=watch, daemon=True).start()
        latencies = []
        queued = []
        session = requests.Session()
        for k in range(a.submissions):
            r = session.post(base + "/processes/levee-failure/execution", json={"inputs": {"scenario": tiny}})
            queued.append(r.json()["jobID"])
            t = time.perf_counter()
            session.get(f"{base}/jobs/{job}")
            latencies.append(time.perf_counter() - t)
        # the submitted jobs wait behind the simulation: dismiss them
        for q in queued:
            session.delete(f"{base}/jobs/{q}")
        while True:
            s = session.get(f"{base}/jobs/{job}").json()
            if s["status"] in ("successful", "failed"):
                break
            t = time.perf_counter()
            session.get(f"{base}/jobs/{job}")
            latencies.append(time.perf_counter() - t)
            time.sleep(0.05)
        subs.join(timeout=60)
        stop.set()
        loaded = run_time(base, job)
        csv_rows = len(session.get(f"{base}/jobs/{job}/probes?f=csv").text.splitlines()) - 1
        # every frame the job published: a late subscriber gets them all from the replay
        late = []
        asyncio.run(subscriber(url, late))
        published = late[0][0]
        proc.terminate()
        proc.wait()
    lat = sorted(latencies)
    p = lambda q: lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3
    full = [r for r in results if r[1] == 0]
    frames = [r[0] for r in full]
    print(json.dumps({
        "preset": a.preset,
        "subscribers": a.subscribers,
        "submissions": a.submissions,
        "get_job_latency_ms": {"p50": round(p(0.5), 2), "p99": round(p(0.99), 2), "max": round(lat[-1] * 1e3, 2), "samples": len(lat)},
        "subscribers_done": len(results),
        "subscribers_lagged": len(results) - len(full),
        "frames_per_full_subscriber": {"min": min(frames) if frames else None, "max": max(frames) if frames else None},
        "frames_published": published,
        "full_subscribers_with_every_frame": sum(1 for f in frames if f == published),
        "probe_rows": csv_rows,
        "server_peak_rss_mb": round(peak[0] / 1024, 1),
        "simulation_process_peak_rss_mb": round(peak[1] / 1024, 1),
        "simulation_wall_s": {"alone": round(alone, 2), "under_load": round(loaded, 2), "slowdown": round(loaded / alone - 1, 4)},
    }, indent=1))


if __name__ == "__main__":
    main()
