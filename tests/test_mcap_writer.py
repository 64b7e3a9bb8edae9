"""umi_ingest.camera.video + umi_ingest.output.mcap_writer: a simulated camera passed through into
an episode MCAP, read back, decoded, and checked by Rerun; atomic writes; JPEG mode;
the re-encoding fallback."""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_width import simulated  # the session cache tests/test_width.py keeps

from schemas import mcap_format as M
from schemas.poses import invert_T
from schemas.versioning import EPISODE_MCAP
from umi_ingest.camera.video import H264Passthrough, encode_jpeg, nal_unit_types
from umi_ingest.output.mcap_writer import EpisodeWriter, orientations_xyzw, tmp_path_for
from umi_sim.session import SimConfig

RERUN = Path(sys.executable).parent / "rerun"
FIRST, LAST = 40, 200  # the episode's source frames (inclusive); keyframes every 30 frames
# Under pytest-xdist, the modules sharing simulated() sessions run in one process.
pytestmark = pytest.mark.xdist_group("sim-sessions")


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    # The same session tests/test_width.py uses, so one run simulates it once.
    return simulated(
        tmp_path_factory,
        "seed0-0.35min-occlusion",
        SimConfig(seed=0, minutes=0.35, faults=("tag_occlusion",)),
    )


def rerun(*args) -> subprocess.CompletedProcess:
    assert RERUN.exists(), f"rerun CLI not found next to {sys.executable}"
    return subprocess.run(
        [str(RERUN), *map(str, args)], capture_output=True, text=True, timeout=120
    )


def write_episode(session: Path, path: Path, mode: str = "video", fail_at: int | None = None):
    """A writer test's mini ingest: ground-truth poses and widths at every frame."""
    raw = (session / "session.json").read_bytes()
    doc = json.loads(raw)
    cam = next(c for c in doc["cameras"] if c["side"] == "right")
    ext = next(t for t in doc["trackers"] if t["role"] == "right_gripper")["extrinsics"]
    T_tracker_tcp = np.array(ext["T_tracker_tcp"])
    T_tracker_camera = np.array(ext["T_tracker_camera"])
    truth = np.load(session / "ground_truth" / "right_camera.npz")
    t_ns = truth["t_exposure_host_ns"]
    clock = {"right_camera.offset_ns": 34_000_000, "right_camera.confidence": 0.9,
             "right_camera.source": "estimated", "right_camera.method": "test"}  # fmt: skip
    with (
        H264Passthrough(session / cam["video_file"], decode="rgb" if mode == "jpeg" else None) as v,
        EpisodeWriter(
            path, doc, M.episode_id(doc["session_id"], 0), session_json=raw,
            metadata={M.META_CLOCK: clock, M.META_QC: {"right_camera.lost_frames": 0}},
        ) as w,
    ):  # fmt: skip
        w.add_log(int(t_ns[FIRST + 5]), "warning", "one outlier rejected")
        w.add_log(int(t_ns[FIRST]), "info", "episode starts")
        # Video: packets passed through (lead-in included); JPEG: each decoded frame encoded.
        if mode == "video":
            frames = ((f.index, f) for f in v.frames(FIRST, LAST + 1))
        else:
            frames = v.decoded(FIRST, LAST + 1)
        for index, f in frames:
            t = int(t_ns[index])
            if mode == "video":
                w.add_video_frame("right", t, f.data, f.keyframe, decode_only=f.lead_in)
                if f.lead_in:
                    continue
            else:
                w.add_jpeg("right", t, encode_jpeg(f, quality=85))
            first = index == FIRST
            if first:
                w.add_calibration("right", t, cam["intrinsics"])
            if fail_at is not None and index == fail_at:
                raise RuntimeError("simulated crash in the middle of an episode")
            T_world_tcp = truth["T_world_tcp"][index]
            tf = {M.tracker_frame("right"): (M.WORLD_FRAME, T_world_tcp @ invert_T(T_tracker_tcp))}
            if first:
                tf[M.tcp_frame("right")] = (M.tracker_frame("right"), T_tracker_tcp)
                tf[M.camera_frame("right")] = (M.tracker_frame("right"), T_tracker_camera)
            w.add_transforms(t, tf)
            w.add_tcp_pose("right", t, T_world_tcp)
            w.add_gripper_state("right", t, truth["width_m"][index], True, 0.0, "finger_tags")
            w.add_tracking_quality(
                "right", t, valid=True, tracking_result=200, gap_ms=4.5,
                position_covariance=np.eye(3) * 1e-6, orientation_covariance=np.eye(3) * 1e-4,
            )  # fmt: skip
    return raw, t_ns


@pytest.fixture(scope="module")
def episode(session, tmp_path_factory):
    path = tmp_path_factory.mktemp("episode") / "sim-000000_ep0000.mcap"
    raw, t_ns = write_episode(session, path)
    return path, raw, t_ns


def read_messages(path: Path):
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = [(c.topic, m.log_time, m.publish_time, d)
                for _, c, m, d in reader.iter_decoded_messages(log_time_order=False)]  # fmt: skip
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
    return msgs, metadata, attachments


def test_read_back(episode):
    path, raw, t_ns = episode
    msgs, metadata, attachments = read_messages(path)
    n, lead_in = LAST - FIRST + 1, FIRST - 30
    counts: dict[str, int] = {}
    for topic, _, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == {
        "/right_camera/video": n + lead_in,
        "/right_camera/calibration": 1,
        M.TF_TOPIC: n,
        "/right_tcp/pose": n,
        "/right_gripper/state": n,
        "/right_tracker/quality": n,
        M.LOG_TOPIC: 2,
    }
    times = [m[1] for m in msgs]
    assert times == sorted(times), "written in file order = time order"
    for topic, log_ns, pub_ns, d in msgs:
        assert log_ns == pub_ns
        stamps = [tf.timestamp for tf in d.transforms] if topic == M.TF_TOPIC else [d.timestamp]
        assert all(s.ToNanoseconds() == log_ns for s in stamps), topic
    video = [(t, d) for topic, t, _, d in msgs if topic == "/right_camera/video"]
    assert [t for t, _ in video] == t_ns[30 : LAST + 1].tolist()
    assert video[0][1].format == "h264" and video[0][1].frame_id == "right_camera"
    assert {7, 8, 5} <= set(nal_unit_types(video[0][1].data))  # SPS, PPS, IDR

    session_md = metadata[M.META_SESSION]
    assert set(metadata) == set(M.METADATA_NAMES)
    for name, keys in M.METADATA_REQUIRED_KEYS.items():
        assert set(keys) <= set(metadata[name]), name
    assert session_md["frame_count"] == str(n) and session_md["arms"] == "right"
    assert session_md["t_start_ns"] == str(t_ns[FIRST]) and session_md["t_end_ns"] == str(
        t_ns[LAST]
    )
    assert session_md["video_decode_only.right_camera"] == str(lead_in)
    assert metadata[M.META_SOFTWARE]["schema_version"] == EPISODE_MCAP
    assert metadata[M.META_CLOCK]["right_camera.confidence"] == "0.9"
    assert metadata[M.META_CALIBRATION]["world_frame"].startswith("static_reference:")
    assert json.loads(metadata[M.META_CALIBRATION]["right_camera.intrinsics"])["width"] == 480
    (att,) = attachments
    assert (att.name, att.media_type, att.data) == (M.SESSION_ATTACHMENT, "application/json", raw)
    assert att.log_time == t_ns[FIRST]
    info = M.read_episode_info(path)
    assert info.message_counts["/right_tcp/pose"] == n and info.attachments == ("session.json",)


def test_passthrough_video_decodes_to_the_source_frames(episode, session):
    path, _, _ = episode
    msgs, _, _ = read_messages(path)
    payloads = [d.data for topic, _, _, d in msgs if topic == "/right_camera/video"]
    codec = av.CodecContext.create("h264", "r")
    decoded = []
    # One access unit per message; the parser holds the last until flushed with None.
    for data in [*payloads, None]:
        for packet in codec.parse(data):
            decoded += [f.to_ndarray() for f in codec.decode(packet)]
    decoded += [f.to_ndarray() for f in codec.decode(None)]
    with av.open(str(session / "right_camera.mp4")) as container:
        source = [f.to_ndarray() for f in container.decode(video=0)][30 : LAST + 1]
    assert len(decoded) == len(source) == len(payloads)
    assert all(np.array_equal(a, b) for a, b in zip(decoded, source, strict=True))


def test_rerun_checks_converts_and_shows_video_transforms_and_log(episode, tmp_path):
    path, _, _ = episode
    for args in (("mcap", "check", path), ("mcap", "check", "--full", path)):
        check = rerun(*args)
        assert check.returncode == 0, check.stdout + check.stderr
        assert "/right_camera/video" in check.stdout
    rrd = tmp_path / "episode.rrd"
    conv = rerun("mcap", "convert", path, "-o", rrd)
    assert conv.returncode == 0 and rrd.stat().st_size > 0, conv.stdout + conv.stderr
    verify = rerun("rrd", "verify", rrd)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    printed = rerun("rrd", "print", rrd)
    assert printed.returncode == 0, printed.stderr
    lines = printed.stdout.splitlines()

    def rows(entity: str, column: str) -> int:
        hits = [ln for ln in lines if f"- {entity} -" in ln and column in ln]
        return sum(int(ln.split(" with ")[1].split()[0]) for ln in hits)

    n = LAST - FIRST + 1
    assert rows("/right_camera/video", "VideoStream:sample") == n + FIRST - 30
    assert rows("/right_camera/video", "VideoStream:codec") > 0
    assert rows("/tf", "Transform3D:translation") == n + 2  # plus the two static extrinsics
    assert rows("/right_camera/calibration", "Pinhole:image_from_camera") == 1
    assert rows("/right_tcp/pose", "InstancePoses3D:translations") == n
    assert rows("/log", "TextLog:text") == 2
    assert rows("/right_gripper/state", "umi.GripperState:message") == n


def test_jpeg_episode_passes_rerun(session, tmp_path):
    path = tmp_path / "sim-000000_ep0000.mcap"
    write_episode(session, path, mode="jpeg")
    info = M.read_episode_info(path)
    assert info.channels["/right_camera/image"] == "foxglove.CompressedImage"
    assert "/right_camera/video" not in info.channels
    assert info.message_counts["/right_camera/image"] == LAST - FIRST + 1
    check = rerun("mcap", "check", path)
    assert check.returncode == 0, check.stdout + check.stderr
    rrd = tmp_path / "jpeg.rrd"
    assert rerun("mcap", "convert", path, "-o", rrd).returncode == 0
    printed = rerun("rrd", "print", rrd)
    assert "EncodedImage:blob" in printed.stdout


def test_a_crash_leaves_neither_mcap_nor_tmp(session, tmp_path):
    path = tmp_path / "sim-000000_ep0000.mcap"
    tmp = tmp_path_for(path)
    assert tmp.name == "sim-000000_ep0000.mcap.tmp"
    tmp.write_bytes(b"left behind by a run that was killed")
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_episode(session, path, fail_at=150)
    assert not path.exists() and not tmp.exists()
    assert list(tmp_path.iterdir()) == []


def test_the_final_name_appears_only_when_complete(session, tmp_path):
    doc = json.loads((session / "session.json").read_text())
    path = tmp_path / "sim-000000_ep0003.mcap"
    with EpisodeWriter(path, doc, "sim-000000_ep0003") as w:
        w.add_tcp_pose("right", 10, np.eye(4))
        assert tmp_path_for(path).exists() and not path.exists()
    assert path.exists() and not tmp_path_for(path).exists()
    assert M.read_episode_info(path).metadata[M.META_SESSION]["episode_index"] == "3"


def test_the_writer_refuses_what_the_format_forbids(session, tmp_path):
    doc = json.loads((session / "session.json").read_text())
    path = tmp_path / "x_ep0000.mcap"
    cases = {
        "first video message must be a keyframe": lambda w: w.add_video_frame(
            "right", 1, b"\x00\x00\x01\x41", keyframe=False
        ),
        "earlier than the last": lambda w: (
            w.add_tcp_pose("right", 5, np.eye(4)), w.add_tcp_pose("right", 4, np.eye(4))
        ),
        "carry SPS, PPS": lambda w: w.add_video_frame(
            "right", 1, b"\x00\x00\x01\x65", keyframe=True  # an IDR slice alone
        ),
        "video or image": lambda w: (
            w.add_jpeg("right", 1, b"jpg"), w.add_video_frame("right", 1, b"", keyframe=True)
        ),
        "unknown frame": lambda w: w.add_transforms(1, {"right_wrist": ("world", np.eye(4))}),
        "one message per frame": lambda w: (
            w.add_tcp_pose("right", 1, np.eye(4)),
            w.add_gripper_state("right", 1, 0.04, True, 0.0, "encoder"),
            w.add_tcp_pose("right", 2, np.eye(4)),  # and no gripper state at 2
        ),
        "no frames": lambda w: w.add_log(1, "info", "nothing else"),
    }  # fmt: skip
    for message, act in cases.items():
        with pytest.raises(ValueError, match=message):
            with EpisodeWriter(path, doc, "x_ep0000") as w:
                act(w)
        assert not path.exists() and not tmp_path_for(path).exists(), message


def test_fusion_decision_orientations_converted_once_match_each_frames_own(session, tmp_path):
    """Ingest converts a session's raw poses to quaternions once and hands the writer each
    frame's rows: they must be what the writer computes from the poses, NaN where none."""
    truth = np.load(session / "ground_truth" / "right_camera.npz")
    T = truth["T_world_tcp"][:12].copy()
    T[3] = np.nan  # a sample without a pose
    once = orientations_xyzw(T)
    assert np.isnan(once[3]).all() and np.isfinite(np.delete(once, 3, axis=0)).all()
    for k in (0, 5, 11):
        assert np.array_equal(orientations_xyzw(T[k : k + 1]), once[k : k + 1])
    doc = json.loads((session / "session.json").read_text())
    path = tmp_path / "x_ep0000.mcap"
    with pytest.raises(ValueError, match="orientations of shape"):
        with EpisodeWriter(path, doc, "x_ep0000") as w:
            w.add_fusion_decisions(
                "right", 1, sample_t_ns=np.arange(3), reason=np.zeros(3, np.int64),
                T_world_tracker=T[:3], T_universe_world=np.eye(4), orientation_xyzw=once[:2],
            )  # fmt: skip
    assert not path.exists() and not tmp_path_for(path).exists()


def test_episode_starting_on_a_keyframe_has_no_lead_in(session):
    with H264Passthrough(session / "right_camera.mp4") as v:
        assert v.info.passthrough and v.info.keyframes[:3] == (0, 30, 60)
        frames = list(v.frames(60, 65))
        assert [f.index for f in frames] == [60, 61, 62, 63, 64]
        assert frames[0].keyframe and not any(f.lead_in for f in frames)
        assert v.keyframe_at_or_before(89) == 60


def _b_frame_video(path: Path, n: int = 40) -> list[np.ndarray]:
    """A small H.264 MP4 with B-frames, like a phone or an untuned recorder writes."""
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (160, 120))
    images = [np.roll(base, 2 * k, axis=1) for k in range(n)]
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30, options={"bf": "2", "g": "12", "crf": "20"})
        s.width, s.height, s.pix_fmt = 160, 120, "yuv420p"
        for k, image in enumerate(images):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = k, Fraction(1, 30)
            for packet in s.encode(frame):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)
    return images


def test_b_frames_fall_back_to_reencoding(tmp_path):
    path = tmp_path / "bframes.mp4"
    images = _b_frame_video(path)
    with H264Passthrough(path, decode="rgb") as v:
        assert not v.info.passthrough and "B-frames" in v.info.reason
        out = list(v.frames(5, 30))
    assert [f.index for f in out] == list(range(5, 30))
    assert out[0].keyframe and {7, 8, 5} <= set(nal_unit_types(out[0].data))
    assert not any(f.lead_in for f in out)
    # Re-encoded frames are the source frames in display order, up to coding loss.
    for f in out:
        assert np.abs(f.image.astype(int) - images[f.index]).mean() < 12, f.index
