"""umi view: .rrd files from an episode, a raw session and a shard folder, read back for real.

Each test writes an .rrd with ``viewer.save_rrd`` (or the CLI), checks it with ``rerun rrd verify``
and reads it back with ``rerun.chunk.RrdReader``: entity paths, row counts against the inputs
(frames, video messages, samples), and a few values against the source files.
"""

from __future__ import annotations

import io
import json
import shutil
import socket
import subprocess
import sys
import urllib.request
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import webdataset as wds
from mcap.reader import make_reader
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from schemas import mcap_format as M
from schemas.actions import action_chunks
from schemas.episode_read import iter_camera_frames, read_episode
from schemas.fusion_decisions import Decision
from schemas.labels import LabelsDocument, labels_path_for, render_sentence, save_labels
from schemas.raw_logs import read_timestamps_csv, read_tracker_log
from schemas.session import load_session
from schemas.shard_format import (
    INSTRUCTIONS_AUGMENTED_FILE,
    INSTRUCTIONS_FILE,
    instruction_key,
    sample_key,
    validate_sample,
)
from viewer.api import save_rrd
from viewer.cli import app, make_view_command, serve
from viewer.raw_overlay import raw_samples
from viewer.session import suspected_outliers

RERUN = str(Path(sys.executable).parent / "rerun")


# --- helpers ------------------------------------------------------------------------------------


class Readback:
    """Temporal rows per entity and the columns of an .rrd, via rerun.chunk.RrdReader."""

    def __init__(self, path: Path):
        reader = RrdReader(path)
        self.blueprints = reader.blueprints()
        self.rows: Counter[str] = Counter()
        self.static: set[str] = set()
        self.batches: dict[str, list[pa.RecordBatch]] = {}
        for chunk in reader.store().stream():
            entity = chunk.entity_path.lstrip("/")
            if chunk.is_static:
                self.static.add(entity)
                continue
            self.rows[entity] += chunk.num_rows
            self.batches.setdefault(entity, []).append(chunk.to_record_batch())

    def column(self, entity: str, name: str) -> list:
        """One component column of an entity, row by row (each row a list of instances)."""
        out = []
        for b in self.batches[entity]:
            if name in b.schema.names:
                out += b.column(name).to_pylist()
        return out

    def entities(self) -> set[str]:
        return set(self.rows) | self.static


def verify(path: Path) -> None:
    r = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def first_episode(episodes_dir: Path) -> Path:
    """The fixture's longest episode (more frames, more to check)."""
    return max(sorted(episodes_dir.glob("*.mcap")), key=lambda p: p.stat().st_size)


def make_labels(ep) -> LabelsDocument:
    n = ep.n_frames
    a, b = n // 3, 2 * n // 3
    step = {
        "clip_id": "c0",
        "hand": "right",
        "object": "yellow sponge",
        "variants": {"rewrites": ["Use your right hand to wipe."], "simplified": ["Wipe."]},
        "provenance": {"labeler": "human", "edited_fields": []},
    }
    doc = {
        "schema_version": "1.0",
        "episode_id": ep.episode_id,
        "frame_count": n,
        "source": {"session_id": ep.session_id, "episode_file": ep.path.name, "task_id": "A038"},
        "clips": [
            {
                "clip_id": "c0",
                "frame_start": 0,
                "frame_end": n,
                "task_id": "A038",
                "instruction": "Wipe the table with the sponge.",
            }
        ],
        "steps": [
            {
                **step,
                "step_id": "s0",
                "frame_start": 5,
                "frame_end": a,
                "primitive": "reach",
                "sentence": render_sentence("reach", "yellow sponge", "right"),
            },
            {
                **step,
                "step_id": "s1",
                "frame_start": b,
                "frame_end": n,
                "primitive": "wipe",
                "sentence": render_sentence("wipe", "yellow sponge", "right"),
            },
        ],
    }
    return LabelsDocument.from_json(doc, "test labels")


def video_payloads(path: Path, topic: str) -> list[bytes]:
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo

    with path.open("rb") as f:
        return [
            CompressedVideo.FromString(m.data).data
            for _, _, m in make_reader(f).iter_messages(topics=[topic])
        ]


# --- episode ------------------------------------------------------------------------------------


def test_episode_rrd_has_every_frame_pose_video_and_labels(sim_episodes, tmp_path):
    _, episodes = sim_episodes
    path = first_episode(episodes)
    ep = read_episode(path)
    labels_file = tmp_path / "labels.json"
    save_labels(labels_file, make_labels(ep))
    out = tmp_path / "ep.rrd"
    summary = save_rrd(path, out, labels=labels_file)
    verify(out)
    rb = Readback(out)
    assert rb.blueprints, "the .rrd carries its default blueprint"
    n = ep.n_frames
    counts = M.read_episode_info(path).message_counts
    for side in ep.arms:
        assert rb.rows[f"world/{side}_tcp"] == n
        assert rb.rows[f"world/{side}_camera"] == n
        video = f"world/{side}_camera/image"
        # every MCAP video message (frames and decode-only ones), bytes unchanged
        assert rb.rows[video] == counts[M.topic(side, "video")] >= n
        samples = rb.column(video, "VideoStream:sample")
        assert bytes(samples[0][0]) == video_payloads(path, M.topic(side, "video"))[0]
        assert rb.rows[f"plots/validity/{side}/pose_valid"] == n
        assert rb.rows[f"plots/gripper/{side}"] == int(np.isfinite(ep.arms[side].width_m).sum())
        assert f"world/{side}_trajectory" in rb.static
        # the logged TCP translation is the episode's pose (float32 storage)
        tr = np.array([row[0] for row in rb.column(f"world/{side}_tcp", "Transform3D:translation")])
        np.testing.assert_allclose(tr, ep.arms[side].T_world_tcp[:, :3, 3], atol=1e-5)
    assert rb.rows["log/labels"] == 3  # one clip, two steps
    docs = rb.column("labels/current_step", "TextDocument:text")
    # (unlabelled) before s0, s0, (unlabelled) gap, s1
    assert len(docs) == 4 and "(unlabelled)" in docs[0][0] and "Wipe." in docs[3][0]
    assert {"episode/info", "episode/qc", "world"} <= rb.static
    # the summary is the account of what the file holds
    assert {e: r for e, r in summary.rows.items() if r} == dict(rb.rows)
    assert summary.frames == n and not summary.dropped


def jpeg_copy(src: Path, dst: Path) -> int:
    """Rewrite an episode with ``/{side}_camera/image`` JPEG topics instead of video (the format's
    alternative); everything else copied. Returns the frame count."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.decoder import DecoderFactory
    from mcap_protobuf.writer import Writer

    ep = read_episode(src)
    jpegs = {
        side: {
            int(ep.t_ns[k]): cv2.imencode(".jpg", img[..., ::-1])[1].tobytes()
            for k, img in iter_camera_frames(src, side, ep.t_ns)
        }
        for side in ep.cameras
    }
    with src.open("rb") as f, dst.open("wb") as out:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        w = Writer(out)
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            t = message.log_time
            if channel.topic.endswith("_camera/video"):
                side = channel.topic[1:].split("_")[0]
                if t in jpegs[side]:
                    img = CompressedImage(frame_id=msg.frame_id, data=jpegs[side][t], format="jpeg")
                    img.timestamp.FromNanoseconds(t)
                    w.write_message(M.topic(side, "image"), img, t, t)
                continue
            w.write_message(channel.topic, msg, t, t)
        f.seek(0)
        for m in make_reader(f).iter_metadata():
            w._writer.add_metadata(m.name, dict(m.metadata))
        w.finish()
    return ep.n_frames


def test_jpeg_episode_logs_encoded_images(sim_episodes, tmp_path):
    _, episodes = sim_episodes
    src = min(sorted(episodes.glob("*.mcap")), key=lambda p: p.stat().st_size)
    path = tmp_path / src.name
    n = jpeg_copy(src, path)
    assert read_episode(path).cameras == {"right": "image", "left": "image"}
    out = tmp_path / "jpeg.rrd"
    save_rrd(path, out)
    verify(out)
    rb = Readback(out)
    for side in ("right", "left"):
        entity = f"world/{side}_camera/image"
        assert rb.rows[entity] == n  # one image per frame, no decode-only messages
        blobs = rb.column(entity, "EncodedImage:blob")
        assert bytes(blobs[0][0])[:3] == b"\xff\xd8\xff"
        assert rb.column(entity, "frame") == list(range(n))


def test_cli_saves_beside_the_episode_with_its_sidecar_when_no_display(
    sim_episodes, tmp_path, monkeypatch
):
    _, episodes = sim_episodes
    src = min(sorted(episodes.glob("*.mcap")), key=lambda p: p.stat().st_size)
    path = tmp_path / src.name
    shutil.copy(src, path)
    ep = read_episode(path)
    save_labels(labels_path_for(path), make_labels(ep))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"}).invoke(
        app, ["view", str(path)]
    )
    assert result.exit_code == 0, result.output
    out = path.with_suffix(".rrd")
    assert out.is_file() and "no display" in result.output and out.name in result.output
    verify(out)
    rb = Readback(out)
    assert rb.rows["log/labels"] == 3 and "labels/current_step" in rb.rows
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file left behind"


def test_episode_mcap_converts_in_plain_rerun(sim_episodes, tmp_path):
    _, episodes = sim_episodes
    path = first_episode(episodes)
    ep = read_episode(path)
    out = tmp_path / "converted.rrd"
    r = subprocess.run(
        [RERUN, "mcap", "convert", str(path), "-o", str(out)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    verify(out)
    rb = Readback(out)
    counts = M.read_episode_info(path).message_counts
    for side in ep.arms:
        topic = M.topic(side, "video")
        assert rb.rows[topic.lstrip("/")] == counts[topic]
        assert rb.column(topic.lstrip("/"), "VideoStream:sample")
    # world -> tracker for every arm at every frame, plus the static extrinsics
    tf = M.TF_TOPIC.lstrip("/")
    translations = [t for row in rb.column(tf, "Transform3D:translation") for t in row]
    assert len(translations) >= ep.n_frames * len(ep.arms)
    parents = {p for row in rb.column(tf, "Transform3D:parent_frame") for p in row}
    assert "world" in parents


# --- raw session --------------------------------------------------------------------------------


def test_session_rrd_shows_raw_streams_and_lost_frames(sim_episodes, tmp_path):
    session, _ = sim_episodes
    out = tmp_path / "session.rrd"
    summary = save_rrd(session, out)
    verify(out)
    rb = Readback(out)
    doc = load_session(session)
    for cam in doc["cameras"]:
        name = cam["name"]
        ts = read_timestamps_csv(session / cam["timestamps_file"])
        assert rb.rows[f"cameras/{name}/video"] == ts.n_data_rows  # one sample per video frame
        lost = rb.column(f"plots/cameras/{name}/lost_frames", "Scalars:scalars")
        truth = np.load(session / "ground_truth" / f"{name}.npz")
        assert sum(v[0] for v in lost) == len(truth["dropped_counters"])
    for tr in doc["trackers"]:
        log = read_tracker_log(session / tr["pose_log"], tr["pose_format"])
        finite = int(np.isfinite(log.T).all(axis=(1, 2)).sum())
        assert rb.rows[f"openvr/{tr['role']}"] == finite
        assert f"openvr/samples/{tr['role']}" in rb.static
        assert rb.rows[f"plots/trackers/{tr['role']}/trustworthy"] == len(log)
    assert rb.rows["log/events"] == 6  # three START / STOP pairs
    assert "session" in rb.static
    assert {e: r for e, r in summary.rows.items() if r} == dict(rb.rows)


def test_damaged_session_still_shows_and_reports_what_is_broken(sim_episodes, tmp_path):
    session, _ = sim_episodes
    bad = tmp_path / "bad"
    shutil.copytree(session, bad, ignore=shutil.ignore_patterns("ground_truth"))
    video = bad / "right_camera.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size * 6 // 10])  # cut mid-file
    doc = load_session(bad)
    log = bad / next(t["pose_log"] for t in doc["trackers"] if t["role"] == "right_gripper")
    lines = log.read_text().splitlines()
    lines[100] = "garbage,1,2"
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "bad.rrd"
    summary = save_rrd(bad, out)
    verify(out)
    rb = Readback(out)
    assert rb.rows["cameras/left_camera/video"] > 0  # the intact camera is all there
    assert (
        rb.rows["cameras/right_camera/video"]
        < read_timestamps_csv(bad / "right_camera_timestamps.csv").n_data_rows
    )
    assert any(k.startswith("right_camera video") for k in summary.dropped)
    assert any(k.startswith("right_gripper tracker log") for k in summary.dropped)
    assert rb.rows["plots/cameras/right_camera/lost_frames"] > 0  # timestamps still shown


def test_suspected_outliers_find_the_simulated_glitches(sim_episodes):
    session, _ = sim_episodes
    doc = load_session(session)
    found = true = hits = 0
    for tr in doc["trackers"]:
        log = read_tracker_log(session / tr["pose_log"], tr["pose_format"])
        kind = np.load(session / "ground_truth" / "trackers" / f"{tr['serial']}.npz")["kind"]
        assert len(kind) == len(log)  # no corrupt rows in this session: rows are file rows
        out = suspected_outliers(log.T, log.trustworthy)
        is_outlier = kind == 1
        found, true, hits = (
            found + out.sum(),
            true + is_outlier.sum(),
            hits + (out & is_outlier).sum(),
        )
    assert true > 0
    assert hits / true >= 0.8, (hits, true)
    assert hits / found >= 0.8, (hits, found)


# --- shards -------------------------------------------------------------------------------------


def _npy(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


def make_shards(episode: Path, folder: Path, frames: list[int]) -> np.ndarray:
    """A tiny shard folder (format v1) from one episode, tokens = sample index; the actions."""
    ep = read_episode(episode)
    arms = ep.arms
    A = action_chunks(
        arms["right"].T_world_tcp,
        arms["right"].width_m,
        arms["left"].T_world_tcp,
        arms["left"].width_m,
        frames,
    )
    imgs = {s: dict(iter_camera_frames(episode, s, ep.t_ns, frames)) for s in ("left", "right")}
    folder.mkdir()
    ikey = instruction_key(ep.episode_id, "s0")
    with wds.TarWriter(str(folder / "shard-000000.tar")) as w:
        for i, f in enumerate(frames):
            img = np.concatenate([cv2.resize(imgs[s][f], (384, 384)) for s in ("left", "right")], 1)
            meta = {
                "sub_task_instruction_key": ikey,
                "episode": ep.episode_id,
                "frame": f,
                "session": ep.session_id,
                "step_id": "s0",
                "t_ns": int(ep.t_ns[f]),
                "schema_version": "1.0",
            }
            sample = {
                "__key__": sample_key(ep.episode_id, f),
                "image.jpg": cv2.imencode(".jpg", img[..., ::-1])[1].tobytes(),
                "action.npy": _npy(A[i].astype("<f4")),
                "action_token.npy": _npy(np.full(27, i, dtype="<i2")),
                "meta.json": json.dumps(meta).encode(),
            }
            assert validate_sample(sample, "test", require_tokens=True) == []
            w.write(sample)
        bad = dict(sample, __key__=sample_key(ep.episode_id, 999))
        bad["action.npy"] = _npy(np.zeros((23, 20), "<f4"))
        w.write(bad)  # one broken sample: not shown, counted
    (folder / INSTRUCTIONS_FILE).write_text(json.dumps({ikey: "Wipe the table."}))
    (folder / INSTRUCTIONS_AUGMENTED_FILE).write_text(
        json.dumps({ikey: ["Wipe the table.", "Clean the table."]})
    )
    return A


def test_shard_rrd_draws_chunks_and_token_error(sim_episodes, tmp_path):
    _, episodes = sim_episodes
    frames = [0, 7, 14, 21]
    folder = tmp_path / "shards"
    actions = make_shards(first_episode(episodes), folder, frames)
    offset = np.zeros(20)
    offset[0] = 0.004  # the "tokenizer" is off by 4 mm in right x

    def decode_tokens(tokens: np.ndarray) -> np.ndarray:
        assert tokens.shape == (len(frames), 27) and tokens.dtype == np.int16
        return actions[tokens[:, 0]] + offset

    out = tmp_path / "shards.rrd"
    summary = save_rrd(folder, out, decode_tokens=decode_tokens)
    verify(out)
    rb = Readback(out)
    n = len(frames)
    assert rb.rows["sample/image"] == n
    assert summary.frames == n and sum(summary.dropped.values()) == 1
    for arm in ("right", "left"):
        assert rb.rows[f"action/{arm}/chunk"] == n and rb.rows[f"action/{arm}/decoded"] == n
        strips = rb.column(f"action/{arm}/chunk", "LineStrips3D:strips")
        dims = slice(0, 3) if arm == "right" else slice(10, 13)
        # the strip starts at the current TCP and then follows the chunk's 24 positions
        np.testing.assert_allclose(np.array(strips[1][0])[1:], actions[1, :, dims], atol=1e-6)
        assert len(rb.column(f"action/{arm}/steps", "Points3D:positions")[0]) == 24
    err_r = [v[0] for v in rb.column("plots/token_error/right/position_mm", "Scalars:scalars")]
    err_l = [v[0] for v in rb.column("plots/token_error/left/position_mm", "Scalars:scalars")]
    np.testing.assert_allclose(err_r, 4.0, atol=1e-3)
    np.testing.assert_allclose(err_l, 0.0, atol=1e-3)
    info = rb.column("sample/info", "TextDocument:text")
    assert "Wipe the table." in info[0][0] and "Clean the table." in info[0][0]


def test_cli_tokenizer_is_wired_through_a_loader(sim_episodes, tmp_path):
    _, episodes = sim_episodes
    folder = tmp_path / "shards"
    actions = make_shards(first_episode(episodes), folder, [0, 5])
    loaded = []

    def load(ckpt: Path):
        loaded.append(ckpt)
        return lambda tokens: actions[tokens[:, 0]]

    import typer

    cli = typer.Typer()
    cli.command()(make_view_command(load))
    out = tmp_path / "s.rrd"
    ckpt = tmp_path / "tok.safetensors"
    r = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"}).invoke(
        cli, [str(folder), "-o", str(out), "--tokenizer", str(ckpt)]
    )
    assert r.exit_code == 0, r.output
    assert loaded == [ckpt]
    assert Readback(out).rows["plots/token_error/right/position_mm"] == 2
    # the plain command has no tokenizer: a clear error, exit 2
    r = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"}).invoke(
        app, ["view", str(folder), "--tokenizer", str(ckpt)]
    )
    assert r.exit_code == 2 and "tokenizer" in r.output


# --- CLI errors, web ----------------------------------------------------------------------------


def test_cli_bad_input_is_a_clear_error(sim_episodes, tmp_path):
    session, episodes = sim_episodes
    runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
    r = runner.invoke(app, ["view", str(tmp_path / "nothing.mcap")])
    assert r.exit_code == 2 and "nothing.mcap" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["view", str(tmp_path)])
    assert r.exit_code == 2 and "session.json" in r.output
    bad = tmp_path / "bad.labels.json"
    bad.write_text('{"schema_version": "1.0", "episode_id": "x"}')
    r = runner.invoke(app, ["view", str(first_episode(episodes)), "--labels", str(bad)])
    assert r.exit_code == 2 and "bad.labels.json" in r.output
    r = runner.invoke(app, ["view", str(session), "--labels", str(bad)])
    assert r.exit_code == 2 and "--labels" in r.output
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(first_episode(episodes).read_bytes()[:5000])
    r = runner.invoke(app, ["view", str(broken), "--save", str(tmp_path / "b.rrd")])
    assert r.exit_code == 2 and "broken.mcap" in r.output
    assert not (tmp_path / "b.rrd").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_web_serves_the_viewer_and_gives_its_url(sim_episodes):
    from viewer.api import open_source

    _, episodes = sim_episodes
    src = min(sorted(episodes.glob("*.mcap")), key=lambda p: p.stat().st_size)
    web, grpc = _free_port(), _free_port()
    url, summary = serve(open_source(src), None, web, grpc, block=False)
    assert url.startswith(f"http://localhost:{web}/?url=") and str(grpc) in url
    page = urllib.request.urlopen(f"http://localhost:{web}/", timeout=20).read().decode()
    assert "rerun" in page.lower()
    assert summary.rows["world/right_tcp"] == read_episode(src).n_frames


def test_episode_with_its_session_shows_raw_samples_and_marks_the_glitches(sim_episodes, tmp_path):
    session, episodes = sim_episodes
    path = first_episode(episodes)
    out = tmp_path / "raw.rrd"
    summary = save_rrd(path, out, session=session)
    verify(out)
    rb = Readback(out)
    ep = read_episode(path)
    found, notes = raw_samples(ep, session)
    assert set(found) == set(ep.arms) and not notes
    hits = truth_n = red_n = 0
    for side, r in found.items():
        assert f"world/{side}_raw_samples" in rb.static
        # A 1.1 episode is drawn from its recorded decisions; raw_samples is the 1.0 fallback.
        assert any(n.startswith(f"{side}: ") and "as fusion decided" in n for n in summary.notes)
        kind = np.load(session / "ground_truth" / "trackers" / f"{r.tracker['serial']}.npz")["kind"]
        # the simulator's outliers that OpenVR vouched for, where the episode's track is known
        glitch = (kind[r.rows] == 1) & r.trusted & np.isfinite(r.distance_m)
        red = r.trusted & r.off
        hits, truth_n, red_n = (
            hits + (red & glitch).sum(),
            truth_n + glitch.sum(),
            red_n + red.sum(),
        )
        # the others lie on the fused track: the world-from-universe fit is right
        assert np.mean(r.off[r.trusted & ~glitch]) < 0.01
    assert truth_n > 0 and hits / truth_n >= 0.8 and hits / max(red_n, 1) >= 0.8, (
        hits,
        truth_n,
        red_n,
    )


def test_episode_draws_the_fusion_decisions_it_records(sim_episodes, tmp_path):
    session, episodes = sim_episodes
    path = first_episode(episodes)
    out = tmp_path / "decisions.rrd"
    summary = save_rrd(path, out)  # no session folder: the episode holds the decisions
    verify(out)
    rb = Readback(out)
    ep = read_episode(path)
    doc = json.loads((session / "session.json").read_text())
    calib = ep.metadata[M.META_CALIBRATION]
    hits = truth_n = rejected_n = 0
    for side, arm in ep.arms.items():
        rec = arm.fusion
        assert rec is not None and f"world/{side}_raw_samples" in rb.static
        n_acc = int((rec.decision == Decision.ACCEPTED).sum())
        assert any(f"{n_acc} accepted" in n for n in summary.notes if n.startswith(f"{side}: "))
        serial = calib[f"{side}.tracker_serial"]
        tracker = next(t for t in doc["trackers"] if t["serial"] == serial)
        log = read_tracker_log(session / tracker["pose_log"], tracker["pose_format"])
        kind = np.load(session / "ground_truth" / "trackers" / f"{serial}.npz")["kind"]
        # Each recorded sample is a row of the log (same host stamp).
        order = np.argsort(log.host_time_ns, kind="stable")
        j = np.searchsorted(log.host_time_ns[order], rec.sample_t_ns)
        assert (log.host_time_ns[order][j] == rec.sample_t_ns).all()
        glitch = (kind[order][j] == 1) & log.trustworthy[order][j]
        rejected = rec.decision == Decision.REJECTED
        hits += int((rejected & glitch).sum())
        truth_n += int(glitch.sum())
        rejected_n += int(rejected.sum())
    assert truth_n > 0 and hits / truth_n >= 0.9 and hits / max(rejected_n, 1) >= 0.8
