"""umi view on a foreign MCAP (written by other libraries): shown with Rerun's own MCAP support,
with an account of every channel checked against the mcap library's summary.

The ROS 2 bags are real files from ros2/rosbag2's tests (``../shared/fixtures/mcap_foreign``,
README there); the Foxglove recording is written here with mcap-protobuf-support. Each .rrd is
checked with ``rerun rrd verify`` and read back with ``rerun.chunk.RrdReader``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from viewer.api import save_rrd
from viewer.cli import app
from viewer.foreign import CHANNELS_ENTITY

RERUN = str(Path(sys.executable).parent / "rerun")
FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "mcap_foreign"
FOREIGN = [
    "rosbag2_talker/talker.mcap",
    "rosbag2_misc/topics_and_services.mcap",
    "rosbag2_misc/test_bag_for_seek_0.mcap",
]
RUNNER = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})


def fixture(name: str) -> Path:
    path = FIXTURES / name
    if not path.is_file():
        pytest.skip(f"real foreign MCAP fixtures not found: {path} (../shared/fixtures is absent)")
    return path


def verify(path: Path) -> None:
    r = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def readback(path: Path) -> tuple[Counter[str], set[str], dict[str, list]]:
    """Temporal rows per entity, static entities, and the temporal record batches."""
    rows: Counter[str] = Counter()
    static: set[str] = set()
    batches: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream():
        entity = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            static.add(entity)
        else:
            rows[entity] += chunk.num_rows
            batches.setdefault(entity, []).append(chunk.to_record_batch())
    return rows, static, batches


def column(batches: list, name: str) -> list:
    return [v for b in batches if name in b.schema.names for v in b.column(name).to_pylist()]


def mcap_summary(path: Path) -> dict[int, tuple[str, str, str, str, int]]:
    """The mcap library's own account: channel id -> (topic, schema, schema encoding, message
    encoding, messages)."""
    with path.open("rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and s.statistics is not None
    out = {}
    for cid, ch in s.channels.items():
        schema = s.schemas.get(ch.schema_id)
        out[cid] = (
            ch.topic,
            schema.name if schema else "",
            schema.encoding if schema else "",
            ch.message_encoding,
            s.statistics.channel_message_counts.get(cid, 0),
        )
    return out


def check_account(path: Path, rrd: Path, doc: dict) -> dict[str, dict]:
    """The channel account against the mcap summary and the .rrd; channels by topic."""
    verify(rrd)
    rows, static, _ = readback(rrd)
    expected = mcap_summary(path)
    got = {
        c["id"]: (
            c["topic"],
            c["schema"],
            c["schema_encoding"],
            c["message_encoding"],
            c["messages"],
        )
        for c in doc["channels"]
    }
    assert got == expected
    for c in doc["channels"]:
        entity = c["entity"].lstrip("/")
        if c["messages"] == 0:
            assert c["shown"] == "no" and c["rows"] == 0 and "no messages" in c["why"]
        else:  # every channel with messages is shown, decoded or as raw bytes, row for row
            assert c["shown"] in ("decoded", "raw"), c
            assert rows[entity] == c["rows"] == c["messages"], c
    assert CHANNELS_ENTITY in static
    assert doc["kind"] == "mcap" and doc["frames"] == sum(c["messages"] for c in doc["channels"])
    return {c["topic"]: c for c in doc["channels"]}


@pytest.mark.parametrize("name", FOREIGN)
def test_foreign_bag_opens_with_every_channel_accounted_for(name, tmp_path):
    path = fixture(name)
    out = tmp_path / "view.rrd"
    r = RUNNER.invoke(app, ["view", str(path), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["rrd"] == str(out)
    channels = check_account(path, out, doc)
    for topic, c in channels.items():  # the summary on stderr: one line per channel
        line = next(ln for ln in r.stderr.splitlines() if f" {topic}:" in ln)
        assert c["schema"] in line and f"{c['messages']} messages" in line
        assert f"shown: {c['shown']}" in line and c["message_encoding"] in line
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file left behind"
    rows, _, batches = readback(out)
    if name.endswith("talker.mcap"):  # ROS 2 messages Rerun knows are decoded, text included
        assert channels["/topic"]["shown"] == channels["/rosout"]["shown"] == "decoded"
        texts = [t for row in column(batches["topic"], "TextDocument:text") for t in row]
        assert texts == [f"Hello, world! {i}" for i in range(10)]
    if name.endswith("topics_and_services.mcap"):
        # Rerun's default import gives up on this file (a service schema); the fallback shows
        # every channel's bytes, and the notes say why.
        assert channels["/add_two_ints/_service_event"]["shown"] == "raw"
        assert any("AddTwoInts_Event" in n for n in doc["notes"])
        assert column(batches["add_two_ints/_service_event"], "McapMessage:data")


def test_foxglove_recording_is_decoded(tmp_path):
    """An MCAP written with mcap-protobuf-support (Foxglove schemas, no umi metadata)."""
    path = tmp_path / "foxglove.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        for i in range(5):
            t = 1_000_000_000 + i * 20_000_000
            m = Log(level=Log.Level.INFO, message=f"hello {i}", name="test")
            m.timestamp.FromNanoseconds(t)
            w.write_message("/log", m, log_time=t, publish_time=t)
        w.finish()
    summary = save_rrd(path, tmp_path / "fox.rrd")
    doc = summary.as_dict()
    channels = check_account(path, tmp_path / "fox.rrd", doc)
    assert channels["/log"]["shown"] == "decoded" and channels["/log"]["schema"] == "foxglove.Log"
    _, _, batches = readback(tmp_path / "fox.rrd")
    assert [t for row in column(batches["log"], "TextLog:text") for t in row] == [
        f"hello {i}" for i in range(5)
    ]


def test_not_mcap_is_one_line_exit_2(tmp_path):
    for name in ("notes.mcap", "notes.bin"):
        path = tmp_path / name
        path.write_text("these are notes, not an MCAP file\n")
        out = tmp_path / "x.rrd"
        r = RUNNER.invoke(app, ["view", str(path), "-o", str(out)])
        assert r.exit_code == 2, r.output
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), r.output
        assert name in lines[0] and "not an MCAP file" in lines[0]
        assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def test_foreign_mcap_refuses_episode_options(tmp_path):
    path = fixture("rosbag2_misc/test_bag_for_seek_0.mcap")
    labels = tmp_path / "x.labels.json"
    labels.write_text("{}")
    r = RUNNER.invoke(app, ["view", str(path), "--labels", str(labels), "-o", str(tmp_path / "a")])
    assert r.exit_code == 2 and "foreign MCAP" in r.output and "Traceback" not in r.output
