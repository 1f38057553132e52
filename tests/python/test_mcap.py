"""levee's trajectory read with the PyPI `mcap` reader and its protobuf support:
channels, schema names, message counts, one point per grain, probe values in the JSON."""

import csv
import json
import os
import subprocess
import tempfile
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

ROOT = Path(__file__).resolve().parents[2]
LEVEE = os.environ.get("LEVEE_BIN", str(ROOT / "target" / "release" / "levee"))


def run_tiny(out: Path) -> None:
    subprocess.run(
        [LEVEE, "run", str(ROOT / "tests" / "data" / "tiny-levee.json"), "--out", str(out), "--deposits", "off"],
        check=True,
        capture_output=True,
    )


def test_trajectory_reads_with_the_pypi_reader():
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        run_tiny(out)
        rows = list(csv.DictReader(open(out / "probes.csv")))
        with open(out / "trajectory.mcap", "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            topics = {c.topic: c for c in summary.channels.values()}
            schemas = {c.topic: summary.schemas[c.schema_id].name for c in topics.values()}
            assert schemas == {
                "/probes": "levee.Probe",
                "/events": "levee.Event",
                "/log": "levee.Event",
                "/particles": "foxglove.PointCloud",
                "/tf": "foxglove.FrameTransform",
                "/structure": "foxglove.SceneUpdate",
                "/fluid": "foxglove.Grid",
            }
            counts = {}
            clouds = 0
            f.seek(0)
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message in reader.iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic == "/probes":
                    probe = json.loads(message.data)
                    assert "head_m" in probe and "uplift_kn_per_m" in probe
            f.seek(0)
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message, cloud in reader.iter_decoded_messages(
                topics=["/particles"]
            ):
                assert cloud.point_stride == 20
                assert [fl.name for fl in cloud.fields] == ["x", "y", "z", "radius", "speed"]
                assert len(cloud.data) // cloud.point_stride == 100  # one point per grain
                clouds += 1
            assert counts["/probes"] == len(rows)
            assert counts["/tf"] == len(rows)
            assert counts["/structure"] == 1
            f.seek(0)
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            grids = 0
            for schema, channel, message, grid in reader.iter_decoded_messages(topics=["/fluid"]):
                assert [fl.name for fl in grid.fields] == [
                    "pore_pressure_kpa",
                    "head_m",
                    "porosity",
                    "velocity_m_s",
                ]
                assert grid.column_count == 6 and len(grid.data) == 6 * 3 * grid.cell_stride
                grids += 1
            assert grids >= 2
            assert clouds >= 5
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}
            assert set(metadata) >= {"scenario", "scaling", "build"}
            assert json.loads(metadata["scenario"]["json"])["name"] == "tiny-levee"
            assert float(metadata["scaling"]["g_level"]) == 10.0
            attachments = [a.name for a in reader.iter_attachments()]
            assert attachments == ["scenario.json"]
