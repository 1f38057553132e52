"""A levee client in Python: OWSLib for discovery and execution, plain HTTP for the rest.

OWSLib's `Processes` (0.35) lists the processes, describes them and executes them, but it does
not poll a job or fetch its results; `requests` does that. Run it against a server:

    python3 docs/examples/client.py http://127.0.0.1:8080 api/examples/quick-levee.json
"""

import json
import sys
import time

import requests
from owslib.ogcapi.processes import Processes


def run(server: str, scenario: dict, timeout_s: float = 600.0) -> dict:
    """Submits `scenario` to levee-failure, follows the job and returns its results."""
    p = Processes(server)
    ids = [x["id"] for x in p.processes()]
    assert "levee-failure" in ids, ids
    described = p.process("levee-failure")
    print("inputs:", ", ".join(described["inputs"]))
    # asynchronous execution: a statusInfo with the job's id
    job = p.execute("levee-failure", {"scenario": scenario}, async_=True)["jobID"]
    print("job", job)
    start = time.time()
    while True:
        status = requests.get(f"{server}/jobs/{job}", timeout=10).json()
        print(f"  {status['status']:<10} {status.get('progress', 0):3d} %  {status.get('message', '')}")
        if status["status"] in ("successful", "failed", "dismissed"):
            break
        if time.time() - start > timeout_s:
            raise TimeoutError(f"job {job} still {status['status']} after {timeout_s} s")
        time.sleep(2)
    if status["status"] != "successful":
        raise RuntimeError(f"job {job} ended {status['status']}: {status.get('message')}")
    results = requests.get(f"{server}/jobs/{job}/results", timeout=10).json()
    s = results["summary"]
    print("first settlement at H =", s.get("first_settlement_head_difference_m"), "m")
    print("failure at H =", s.get("failure_head_difference_m"), "m")
    print("probes (CSV):", results["probes_csv"]["href"])
    return results


if __name__ == "__main__":
    server, path = sys.argv[1], sys.argv[2]
    with open(path) as f:
        run(server.rstrip("/"), json.load(f))
