"""levee's service with independent clients: OWSLib, a standard OGC API - Processes
client (landing page, conformance, processes, description, execution), plain HTTP for the job
routes, and schemathesis against the OpenAPI document at /api with every check."""

import json
import os
import socket
import sys
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
import requests
from owslib.ogcapi.processes import Processes

ROOT = Path(__file__).resolve().parents[2]
LEVEE = os.environ.get("LEVEE_BIN", str(ROOT / "target" / "release" / "levee"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    with tempfile.TemporaryDirectory() as d:
        port = free_port()
        proc = subprocess.Popen(
            [LEVEE, "serve", "--bind", f"127.0.0.1:{port}", "--data-dir", d],
            stderr=subprocess.DEVNULL,
        )
        base = f"http://127.0.0.1:{port}"
        try:
            t = time.time()
            while True:
                try:
                    requests.get(base + "/healthz", timeout=1)
                    break
                except requests.ConnectionError:
                    assert time.time() - t < 20, "the server starts"
                    time.sleep(0.05)
            yield base
        finally:
            # also when the server failed to start or a test failed: leave no server behind
            proc.terminate()
            proc.wait(timeout=15)


def tiny() -> dict:
    return json.loads((ROOT / "tests" / "data" / "tiny-levee.json").read_text())


def test_owslib_sees_an_ogc_api_processes_server(server):
    p = Processes(server)
    assert "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core" in p.conformance()["conformsTo"]
    ids = [x["id"] for x in p.processes()]
    assert ids == ["levee-failure", "levee-fragility", "levee-screening", "echo"]
    d = p.process("levee-failure")
    assert "scenario" in d["inputs"]
    assert d["jobControlOptions"] == ["async-execute", "dismiss"]
    # echo, synchronous
    out = p.execute("echo", {"stringInput": "Value1", "doubleInput": 2.5})
    assert out == {"stringInput": "Value1", "doubleInput": 2.5}
    # the simulation, asynchronous: a statusInfo with the job's id
    info = p.execute("levee-failure", {"scenario": tiny()}, async_=True)
    job = info["jobID"]
    t = time.time()
    while True:
        s = requests.get(f"{server}/jobs/{job}").json()
        if s["status"] in ("successful", "failed"):
            break
        assert time.time() - t < 120
        time.sleep(0.2)
    assert s["status"] == "successful", s
    res = requests.get(f"{server}/jobs/{job}/results").json()
    assert res["summary"]["particles"] == 100
    assert res["summary"]["completed"] is True
    csv = requests.get(res["probes_csv"]["href"]).text
    assert csv.splitlines()[0].startswith("stage,time_s")


def test_the_documented_python_client_runs(server):
    # docs/examples/client.py, as the guide shows it: OWSLib to discover and execute, plain
    # HTTP to poll and fetch the results
    sys.path.insert(0, str(ROOT / "docs" / "examples"))
    import client

    res = client.run(server, tiny(), timeout_s=120)
    assert res["summary"]["particles"] == 100
    assert res["summary"]["first_settlement_head_difference_m"] is not None


def test_schemathesis_finds_the_document_and_the_server_in_agreement(server):
    # every check: no server error, status codes, content types, response schemas, schema-valid
    # requests accepted and invalid ones refused, no use after a dismissal (schemathesis.toml
    # holds the one exception, with its reason)
    r = subprocess.run(
        [
            str(Path(sys.executable).parent / "schemathesis"),
            "--config-file",
            str(Path(__file__).with_name("schemathesis.toml")),
            "run",
            f"{server}/api",
            "--checks",
            "all",
            "--max-examples",
            "25",
            "--seed",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "passed" in r.stdout
