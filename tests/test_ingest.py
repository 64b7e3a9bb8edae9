"""`umi ingest` end to end on simulated sessions: real MP4s in, real MCAPs out, checked against the
simulator's ground truth, with rerun's own checker and mcap's reader."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from schemas import catalog
from schemas import mcap_format as M
from schemas.episode_read import read_episode
from schemas.fusion_decisions import Decision, Reject
from schemas.mcap_format import read_episode_info
from schemas.privacy import pseudonym
from schemas.versioning import EPISODE_MCAP
from umi.cli import app
from umi_ingest.inputs import read_inputs
from umi_ingest.privacy import WITHHELD, scrub_collector
from umi_ingest.run import OutputError, ingest_many
from umi_ingest.session import IngestOptions
from umi_sim.session import SimConfig, simulate

RERUN = str(Path(sys.executable).parent / "rerun")
SMALL = (320, 240)  # fault sessions: what matters is the fault, not the pixels
runner = CliRunner(env={"COLUMNS": "200", "NO_COLOR": "1"})


def _truth(session: Path) -> dict:
    return json.loads((session / "ground_truth" / "truth.json").read_text())


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> tuple[Path, Path, list]:
    root = tmp_path_factory.mktemp("ingest")
    session = simulate(root / "s", SimConfig(seed=4, minutes=0.5, task_id="B012")).session_dir
    out = root / "episodes"
    outcomes = ingest_many([session], out, IngestOptions(pseudonym_secret=SECRET))
    return session, out, outcomes


SECRET = "test-secret-not-for-production"


def test_collector_id_reaches_outputs_only_as_its_pseudonym(clean):
    session, out, (outcome,) = clean
    raw_id = json.loads((session / "session.json").read_text())["collector_id"]
    alias = pseudonym(raw_id, SECRET)
    rows = pq.read_table(out / catalog.EPISODES_FILE).to_pylist()
    assert rows and {r["collector_id"] for r in rows} == {alias}
    for row in rows:
        with open(out / row["path"], "rb") as f:
            reader = make_reader(f)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            (attachment,) = list(reader.iter_attachments())
        assert metadata[M.META_SESSION]["collector_id"] == alias
        assert json.loads(attachment.data)["collector_id"] == alias
        assert raw_id not in json.dumps(metadata) and raw_id.encode() not in attachment.data
    for table in out.glob("*.parquet"):
        assert raw_id not in json.dumps(pq.read_table(table).to_pylist(), default=str), table


def test_without_a_secret_a_raw_collector_id_is_withheld_with_a_note(valid_session_dir):
    inputs = read_inputs(valid_session_dir)
    raw_id = inputs.doc["collector_id"]
    scrubbed = scrub_collector(inputs, None)
    assert scrubbed.doc["collector_id"] == WITHHELD
    assert raw_id.encode() not in scrubbed.session_json
    assert any(
        "collector_id" in str(n) and "UMI_PSEUDONYM_SECRET" in str(n) for n in scrubbed.notes
    )
    keyed = scrub_collector(inputs, SECRET)
    assert (
        keyed.doc["collector_id"] == pseudonym(raw_id, SECRET)
        and not keyed.notes[len(inputs.notes) :]
    )
    assert scrub_collector(keyed, "another-secret-entirely").doc == keyed.doc  # already a pseudonym


def _messages(path: Path) -> dict[str, list]:
    by_topic: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, proto in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append((message.log_time, proto))
    return by_topic


def test_clean_session_gives_checked_episodes_and_a_balanced_account(clean):
    session, out, (outcome,) = clean
    assert outcome.status == "ingested" and outcome.episodes
    assert outcome.frames_in == outcome.frames_written + sum(outcome.drops.values())
    assert outcome.drops.get("lost_on_rig", 0) == sum(
        len(np.load(session / "ground_truth" / f"{s}_camera.npz")["dropped_counters"])
        for s in ("right", "left")
    )
    rows = pq.read_table(out / catalog.EPISODES_FILE).to_pylist()
    assert [r["episode_id"] for r in rows] == outcome.episodes
    for row in rows:
        path = out / row["path"]
        check = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True)
        assert check.returncode == 0, check.stdout + check.stderr
        info = read_episode_info(path)
        assert info.schema_version == EPISODE_MCAP
        assert row["frames"] >= 24


def test_episodes_record_the_fusion_decision_on_every_raw_sample(clean):
    session, out, (outcome,) = clean
    truth_uw = np.asarray(_truth(session)["T_universe_world"])
    for episode in outcome.episodes:
        path = out / f"{episode}.mcap"
        ep = read_episode(path)
        msgs = _messages(path)
        for side, arm in ep.arms.items():
            rec = arm.fusion
            assert rec is not None
            # Every raw sample once, each in the message of the first frame at or after it.
            assert (np.diff(rec.sample_t_ns) > 0).all()
            k = rec.sample_frame
            assert (rec.sample_t_ns <= ep.t_ns[k]).all()
            assert (rec.sample_t_ns[k > 0] > ep.t_ns[k[k > 0] - 1]).all()
            assert not (rec.reason & ~np.int64(sum(Reject))).any()
            # The per-frame rejection count of /tracker/quality is the same fusion's.
            rejected = np.bincount(k[rec.decision == Decision.REJECTED], minlength=ep.n_frames)
            quality = [q.rejected_outliers for _, q in msgs[M.topic(side, "tracking")]]
            np.testing.assert_array_equal(rejected[1:], quality[1:])
            # The universe as the static reference gives it (the simulator's truth).
            d = np.linalg.inv(truth_uw) @ rec.T_universe_world
            assert np.abs(d[:, :3, 3]).max() < 1e-3
            # Accepted samples lie on the fused track (raw noise: tenths of a mm).
            acc = (rec.decision == Decision.ACCEPTED) & arm.pose_valid[k]
            T_tracker_tcp = M.metadata_matrix(
                ep.metadata[M.META_CALIBRATION], f"{side}.T_tracker_tcp"
            )
            p_fused = (arm.T_world_tcp[k[acc]] @ np.linalg.inv(T_tracker_tcp))[:, :3, 3]
            # A sample is up to one frame (33 ms) before its frame: a hand moves < 5 cm in that.
            assert np.median(np.linalg.norm(rec.position[acc] - p_fused, axis=1)) < 0.05
            assert not rec.unsupported[arm.pose_valid].any()


def test_poses_widths_and_clock_match_ground_truth(clean):
    session, out, (outcome,) = clean
    truth = _truth(session)
    offset = outcome.clock["right_camera"]
    assert abs(offset["offset_ms"] - truth["clock"]["right_camera"]["offset_ms"]) <= 2.0
    gt = dict(np.load(session / "ground_truth" / "right_camera.npz"))
    pos_err, width_err = [], []
    for episode in outcome.episodes:
        msgs = _messages(out / f"{episode}.mcap")
        for (t, pose), (_, grip) in zip(
            msgs["/right_tcp/pose"], msgs["/right_gripper/state"], strict=True
        ):
            i = int(np.argmin(np.abs(gt["t_exposure_host_ns"] - t)))
            assert abs(gt["t_exposure_host_ns"][i] - t) < 3e6  # the estimated exposure time
            p = pose.pose.position
            pos_err.append(np.linalg.norm([p.x, p.y, p.z] - gt["T_world_tcp"][i][:3, 3]))
            if grip.valid:
                width_err.append(abs(grip.width_m - gt["width_m"][i]))
        assert len(msgs["/right_camera/video"]) >= len(msgs["/right_tcp/pose"])
        assert len(msgs["/tf"]) == len(msgs["/left_tcp/pose"]) == len(msgs["/right_tcp/pose"])
    assert np.median(pos_err) < 1.5e-3 and np.percentile(pos_err, 95) < 4e-3
    assert np.percentile(width_err, 95) < 1e-3


def test_rerun_converts_an_episode_with_video_and_transforms(clean, tmp_path):
    _, out, (outcome,) = clean
    rrd = tmp_path / "e.rrd"
    path = out / f"{outcome.episodes[0]}.mcap"
    done = subprocess.run(
        [RERUN, "mcap", "convert", str(path), "-o", str(rrd)], capture_output=True
    )
    assert done.returncode == 0, done.stderr
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    printed = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True)
    text = printed.stdout + printed.stderr
    assert "right_camera/video" in text and "tf" in text


def test_rerun_skips_unchanged_sessions_and_keeps_the_catalog_whole(clean):
    session, out, (first,) = clean
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.mcap")}
    (again,) = ingest_many([session], out, IngestOptions(pseudonym_secret=SECRET))
    assert again.status == "skipped" and again.episodes == first.episodes
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.mcap")} == stamps
    rows = pq.read_table(out / catalog.SESSIONS_FILE).to_pylist()
    assert len(rows) == 1 and rows[0]["episodes"] == first.episodes
    assert not list(out.glob("*.tmp"))


def test_jpeg_mode_and_parallel_jobs(tmp_path):
    a = simulate(tmp_path / "a", SimConfig(seed=8, minutes=0.25, resolution=SMALL, task_id="F010"))
    b = simulate(tmp_path / "b", SimConfig(seed=9, minutes=0.25, resolution=SMALL, task_id="F010"))
    a, b = a.session_dir, b.session_dir
    opts = IngestOptions(
        image_codec="jpeg", offset_ms=_truth(a)["clock"]["right_camera"]["offset_ms"]
    )
    outcomes = ingest_many([a, b], tmp_path / "out", opts, jobs=2)
    assert sorted(o.status for o in outcomes) == ["ingested", "ingested"]
    episodes = sorted((tmp_path / "out").glob("*.mcap"))
    assert episodes
    msgs = _messages(episodes[0])
    assert "/right_camera/image" in msgs and "/right_camera/video" not in msgs
    assert msgs["/right_camera/image"][0][1].format == "jpeg"
    check = subprocess.run([RERUN, "mcap", "check", str(episodes[0])], capture_output=True)
    assert check.returncode == 0
    sessions = pq.read_table(tmp_path / "out" / catalog.SESSIONS_FILE).to_pylist()
    assert sorted(r["session_id"] for r in sessions) == ["sim-000008", "sim-000009"]


def _ingest_fault(tmp_path, *faults, minutes=0.25):
    config = SimConfig(seed=12, minutes=minutes, resolution=SMALL, faults=faults, task_id="F010")
    s = simulate(tmp_path / "s", config)
    offset = _truth(s.session_dir).get("clock", {}).get("right_camera", {}).get("offset_ms")
    (outcome,) = ingest_many([s.session_dir], tmp_path / "out", IngestOptions(offset_ms=offset))
    return s.session_dir, outcome


@pytest.mark.parametrize(
    ("fault", "expect"),
    [
        ("missing_video", "right_camera.mp4"),
        ("corrupt_session_json", "line"),
        ("truncated_video", "right_camera.mp4"),
    ],
)
def test_unusable_sessions_are_quarantined_with_the_file_named(tmp_path, fault, expect):
    _, outcome = _ingest_fault(tmp_path, fault)
    if outcome.status == "ingested":  # a cut file may still decode its first part
        assert fault == "truncated_video"
        assert outcome.drops.get("no_video_frame", 0) > 0
        return
    assert outcome.status == "quarantined"
    assert expect in outcome.reason + " ".join(outcome.notes)
    record = json.loads(
        (tmp_path / "out" / "quarantine" / f"{outcome.session_id}.json").read_text()
    )
    assert record["reason"] == outcome.reason
    assert not list((tmp_path / "out").glob("*.mcap*"))


def test_timestamp_faults_are_dropped_and_counted(tmp_path):
    session, outcome = _ingest_fault(
        tmp_path, "missing_timestamp_lines", "corrupt_tracker_rows", "unknown_tracker_serial"
    )
    assert outcome.status == "ingested"
    missing = next(f for f in _truth(session)["faults"] if f["name"] == "missing_timestamp_lines")
    n_lines = sum(1 for _ in open(session / "right_camera_timestamps.csv")) - 1
    n_video = len(np.load(session / "ground_truth" / "right_camera.npz")["frame_counter"])
    assert outcome.drops["no_timestamp_row"] == n_video - n_lines > 0
    assert missing["first_missing_line"] == n_lines + 2
    notes = " ".join(outcome.notes)
    bad = next(f for f in _truth(session)["faults"] if f["name"] == "corrupt_tracker_rows")
    assert all(f"line {n}" in notes for n in bad["lines"])
    assert "LHR-0BADCAFE.csv" in notes
    assert outcome.frames_in == outcome.frames_written + sum(outcome.drops.values())


def test_out_of_order_and_extra_timestamps(tmp_path):
    _, outcome = _ingest_fault(tmp_path, "non_monotonic_timestamps")
    assert outcome.drops["timestamp_out_of_order"] >= 4
    _, outcome = _ingest_fault(tmp_path / "x", "extra_timestamp_lines")
    assert outcome.drops["no_video_frame"] == 15


def test_trackers_that_fail(tmp_path):
    _, never = _ingest_fault(tmp_path / "a", "tracker_never_valid")
    # No valid pose at all: no episode could come of it, so it is quarantined with the reason.
    assert never.status == "quarantined" and never.episodes == []
    assert "LHR-" in never.reason and "no trustworthy pose" in never.reason
    assert (tmp_path / "a" / "out" / "quarantine" / f"{never.session_id}.json").is_file()
    session, unplugged = _ingest_fault(tmp_path / "b", "tracker_unplugged", minutes=0.4)
    t_unplug = next(f for f in _truth(session)["faults"] if f["name"] == "tracker_unplugged")
    cut_ns = _truth(session)["host_epoch_ns"] + t_unplug["t_start_s"] * 1e9
    rows = pq.read_table(tmp_path / "b" / "out" / catalog.EPISODES_FILE).to_pylist()
    assert all(r["t_end_ns"] < cut_ns + 0.1e9 for r in rows)
    assert unplugged.drops["invalid_pose_or_width"] > 0


def test_output_that_cannot_be_written(tmp_path, clean):
    session = clean[0]
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    with pytest.raises(OutputError, match="not_a_folder"):
        ingest_many([session], blocker, IngestOptions())
    r = runner.invoke(app, ["ingest", str(session), "-o", str(blocker)])
    assert r.exit_code == 2 and "cannot write" in r.output


def test_output_full_leaves_no_half_episode(tmp_path, clean):
    """A file-size limit makes every write past it fail like a full disk (EFBIG)."""
    session = clean[0]
    out = tmp_path / "full"
    script = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))\n"
        "from umi.cli import app\n"
        f"sys.argv = ['umi', 'ingest', {str(session)!r}, '-o', {str(out)!r}, '--offset-ms', '50']\n"
        "app()\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode != 0
    assert "cannot write" in done.stdout + done.stderr or "File too large" in done.stderr
    assert not [p for p in out.glob("*.mcap") if p.stat().st_size and not _readable(p)]
    assert not list(out.glob("*.mcap.tmp"))


def _readable(p: Path) -> bool:
    try:
        read_episode_info(p)
        return True
    except Exception:  # noqa: BLE001
        return False


def test_cli_ingest_summary_and_quarantine_exit_code(tmp_path, clean):
    good = clean[0]
    bad = tmp_path / "broken"
    shutil.copytree(good, bad, ignore=shutil.ignore_patterns("*.mp4", "ground_truth"))
    doc = json.loads((bad / "session.json").read_text())
    doc["session_id"] = "broken-copy"
    (bad / "session.json").write_text(json.dumps(doc))
    r = runner.invoke(
        app, ["ingest", str(good), str(bad), "-o", str(tmp_path / "o"), "--offset-ms", "50"]
    )
    assert r.exit_code == 1, r.output
    assert "quarantined" in r.output and "frames dropped, by reason" in r.output
    assert "% of raw data used" in r.output
    record = json.loads((tmp_path / "o" / "quarantine" / "broken-copy.json").read_text())
    assert "right_camera.mp4" in record["reason"] + " ".join(record["details"])
    assert not (tmp_path / "o" / "quarantine" / "sim-000004.json").exists()
