"""schemas.mcap_format: custom messages vs their .proto; a real episode MCAP written, read back."""

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf.descriptor import FieldDescriptor
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from schemas import mcap_format as M
from schemas.episode_read import read_episode
from schemas.versioning import EPISODE_MCAP, SchemaVersionError

PROTO_DIR = Path(M.__file__).parent / "proto" / "umi"
RERUN = Path(sys.executable).parent / "rerun"
T0 = 1_700_000_000_000_000_000
DT = 33_333_333

# --- the .proto text and the Python descriptor agree ------------------------------------------

_SCALARS = {
    "double": FieldDescriptor.TYPE_DOUBLE,
    "float": FieldDescriptor.TYPE_FLOAT,
    "bool": FieldDescriptor.TYPE_BOOL,
    "string": FieldDescriptor.TYPE_STRING,
    "bytes": FieldDescriptor.TYPE_BYTES,
    "int32": FieldDescriptor.TYPE_INT32,
    "int64": FieldDescriptor.TYPE_INT64,
    "uint32": FieldDescriptor.TYPE_UINT32,
    "uint64": FieldDescriptor.TYPE_UINT64,
}


def parse_proto(text: str) -> dict:
    """A small parser for our flat .proto files: one message, nested enums, plain fields."""
    text = re.sub(r"//[^\n]*", "", text)
    package = re.search(r"^\s*package\s+([\w.]+)\s*;", text, re.M).group(1)
    message = re.search(r"message\s+(\w+)\s*\{", text)
    body = text[message.end() :]
    enums = {}
    for m in re.finditer(r"enum\s+(\w+)\s*\{([^}]*)\}", body):
        enums[m.group(1)] = {
            n: int(v) for n, v in re.findall(r"(\w+)\s*=\s*(-?\d+)\s*;", m.group(2))
        }
    fields_text = re.sub(r"enum\s+\w+\s*\{[^}]*\}", "", body)
    fields = {
        name: (bool(rep), typ, int(num))
        for rep, typ, name, num in re.findall(
            r"(repeated\s+)?([\w.]+)\s+(\w+)\s*=\s*(\d+)\s*;", fields_text
        )
    }
    return {"package": package, "message": message.group(1), "enums": enums, "fields": fields}


@pytest.mark.parametrize(
    ("proto_file", "cls"),
    [
        ("gripper_state.proto", M.GripperState),
        ("tracking_quality.proto", M.TrackingQuality),
        ("fusion_decisions.proto", M.FusionDecisions),
    ],
)
def test_proto_text_matches_python_descriptor(proto_file, cls):
    parsed = parse_proto((PROTO_DIR / proto_file).read_text())
    desc = cls.DESCRIPTOR
    assert desc.file.name == f"umi/{proto_file}"
    assert desc.full_name == f"{parsed['package']}.{parsed['message']}"
    assert {e.name: {v.name: v.number for v in e.values} for e in desc.enum_types} == parsed[
        "enums"
    ]
    assert set(desc.fields_by_name) == set(parsed["fields"])
    for name, (repeated, typ, number) in parsed["fields"].items():
        f = desc.fields_by_name[name]
        assert f.number == number, name
        assert f.is_repeated == repeated, name  # protobuf 7 dropped `label`
        if typ in _SCALARS:
            assert f.type == _SCALARS[typ], name
        elif typ in parsed["enums"]:
            assert f.type == FieldDescriptor.TYPE_ENUM and f.enum_type.name == typ, name
        else:
            assert f.type == FieldDescriptor.TYPE_MESSAGE and f.message_type.full_name == typ, name


def test_names():
    assert M.topic("right", "video") == "/right_camera/video"
    assert M.topic("left", "gripper") == "/left_gripper/state"
    assert M.TOPIC_SCHEMAS["/right_tracker/quality"] == "umi.TrackingQuality"
    assert M.TOPIC_SCHEMAS[M.TF_TOPIC] == "foxglove.FrameTransforms"
    assert set(M.FRAMES) == {
        "world", "right_tcp", "left_tcp", "right_camera", "left_camera", "right_tracker",
        "left_tracker",
    }  # fmt: skip
    assert M.episode_id("sess-0001", 3) == "sess-0001_ep0003"
    with pytest.raises(ValueError, match="unknown side"):
        M.topic("middle", "video")
    assert M.metadata_strings({"a": "x", "b": 3, "c": 0.1, "d": True, "e": [[1, 0], [0, 1]]}) == {
        "a": "x", "b": "3", "c": "0.1", "d": "true", "e": "[[1,0],[0,1]]",
    }  # fmt: skip


# --- a real episode file ----------------------------------------------------------------------


def _stamp(msg, t_ns):
    msg.timestamp.FromNanoseconds(t_ns)
    return msg


def write_episode(path: Path, schema_version: str = "1.0", software: bool = True) -> bytes:
    session_json = json.dumps({"schema_version": "1.0", "session_id": "sess-0001"}).encode()
    ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 90, np.uint8))
    assert ok
    with path.open("wb") as f, Writer(f) as w:
        side = "right"
        calib = _stamp(CameraCalibration(frame_id=M.camera_frame(side), width=64, height=48), T0)
        calib.distortion_model = "plumb_bob"
        calib.D.extend([0.0] * 5)
        calib.K.extend([50, 0, 32, 0, 50, 24, 0, 0, 1])
        calib.R.extend([1, 0, 0, 0, 1, 0, 0, 0, 1])
        calib.P.extend([50, 0, 32, 0, 0, 50, 24, 0, 0, 0, 1, 0])
        w.write_message(M.topic(side, "calibration"), calib, log_time=T0, publish_time=T0)
        for k in range(3):
            t = T0 + k * DT
            tf = FrameTransforms()
            moving = _stamp(tf.transforms.add(), t)
            moving.parent_frame_id, moving.child_frame_id = M.WORLD_FRAME, M.tracker_frame(side)
            moving.translation.x = 0.01 * k
            moving.rotation.w = 1.0
            if k == 0:  # the static extrinsics ride on the first message
                static = _stamp(tf.transforms.add(), t)
                static.parent_frame_id, static.child_frame_id = (
                    M.tracker_frame(side),
                    M.tcp_frame(side),
                )
                static.translation.z = -0.15
                static.rotation.w = 1.0
            pose = _stamp(PoseInFrame(frame_id=M.WORLD_FRAME), t)
            pose.pose.position.x, pose.pose.position.z = 0.01 * k, -0.15
            pose.pose.orientation.w = 1.0
            image = _stamp(CompressedImage(frame_id=M.camera_frame(side), format="jpeg"), t)
            image.data = jpg.tobytes()
            grip = _stamp(M.GripperState(frame_id=M.tcp_frame(side), width_m=0.04 + 0.001 * k), t)
            grip.valid, grip.gap_ms = True, 0.0
            grip.source = M.GripperState.SOURCE_FINGER_TAGS
            qual = _stamp(M.TrackingQuality(frame_id=M.tracker_frame(side)), t)
            qual.valid = k != 1
            qual.tracking_result = M.TrackingQuality.TRACKING_RESULT_RUNNING_OK
            qual.gap_ms = 4.5
            qual.position_covariance.extend(list(np.eye(3).ravel() * 1e-6))
            qual.orientation_covariance.extend(list(np.eye(3).ravel() * 1e-4))
            qual.outlier_rejected, qual.rejected_outliers = k == 1, k
            qual.tracker_serial = "LHR-1A2B3C4D"
            for name, msg in (
                (M.TF_TOPIC, tf),
                (M.topic(side, "image"), image),
                (M.topic(side, "tcp_pose"), pose),
                (M.topic(side, "gripper"), grip),
                (M.topic(side, "tracking"), qual),
            ):
                w.write_message(name, msg, log_time=t, publish_time=t)
        log = _stamp(
            Log(level=Log.WARNING, message="1 outlier rejected", name="umi.ingest"), T0 + DT
        )
        w.write_message(M.LOG_TOPIC, log, log_time=T0 + DT, publish_time=T0 + DT)

        session = {
            "session_id": "sess-0001",
            "episode_id": "sess-0001_ep0000",
            "episode_index": 0,
            "arms": "right",
            "frame_count": 3,
            "t_start_ns": T0,
            "t_end_ns": T0 + 2 * DT,
            "task_id": "A012",
        }
        w.add_metadata(M.META_SESSION, M.metadata_strings(session))
        w.add_metadata(
            M.META_CALIBRATION,
            M.metadata_strings(
                {"world_frame": "openvr_universe", "right.T_tracker_tcp": np.eye(4).tolist()}
            ),
        )
        w.add_metadata(
            M.META_CLOCK,
            M.metadata_strings(
                {"right_camera.offset_ns": 2_970_000, "right_camera.confidence": 0.9}
            ),
        )
        if software:
            w.add_metadata(
                M.META_SOFTWARE,
                {
                    "software": M.SOFTWARE_NAME,
                    "software_version": "0.1.0",
                    "schema_version": schema_version,
                    "session_schema_version": "1.0",
                },
            )
        w.add_metadata(M.META_QC, M.metadata_strings({"frames": 3, "flags": []}))
        w.add_attachment(
            T0, T0, M.SESSION_ATTACHMENT, M.SESSION_ATTACHMENT_MEDIA_TYPE, session_json
        )
    return session_json


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> tuple[Path, bytes]:
    path = tmp_path_factory.mktemp("mcap") / "sess-0001_ep0000.mcap"
    return path, write_episode(path)


def test_read_back_decoded_messages(episode):
    path, session_json = episode
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == M.PROFILE
        # make_reader's Message.log_time is int ns (mcap_protobuf.reader's is the datetime one).
        msgs = [(c.topic, s.name, m.log_time, m.publish_time, d)
                for s, c, m, d in reader.iter_decoded_messages()]  # fmt: skip
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())

    for topic, schema, log_ns, pub_ns, _ in msgs:
        assert M.TOPIC_SCHEMAS[topic] == schema
        assert log_ns == pub_ns
    times = [m[2] for m in msgs]
    assert times == sorted(times)

    by_topic: dict[str, list] = {}
    for topic, _, log_ns, _, d in msgs:
        by_topic.setdefault(topic, []).append((log_ns, d))
    grips = by_topic["/right_gripper/state"]
    assert [round(d.width_m, 6) for _, d in grips] == [0.04, 0.041, 0.042]
    assert all(d.timestamp.ToNanoseconds() == t for t, d in grips)
    assert grips[0][1].source == M.GripperState.SOURCE_FINGER_TAGS
    quals = [d for _, d in by_topic["/right_tracker/quality"]]
    assert [q.valid for q in quals] == [True, False, True]
    assert quals[1].outlier_rejected and quals[2].rejected_outliers == 2
    assert quals[0].tracking_result == 200 and len(quals[0].position_covariance) == 9
    assert quals[0].tracker_serial == "LHR-1A2B3C4D"
    tfs = [d for _, d in by_topic[M.TF_TOPIC]]
    assert [len(tf.transforms) for tf in tfs] == [2, 1, 1]
    assert tfs[0].transforms[1].child_frame_id == "right_tcp"
    assert tfs[2].transforms[0].translation.x == pytest.approx(0.02)
    poses = [d for _, d in by_topic["/right_tcp/pose"]]
    assert poses[1].frame_id == "world" and poses[1].pose.position.x == pytest.approx(0.01)
    assert by_topic["/log"][0][1].message == "1 outlier rejected"
    assert len(by_topic["/right_camera/image"]) == 3

    assert set(metadata) == set(M.METADATA_NAMES)
    for name, keys in M.METADATA_REQUIRED_KEYS.items():
        assert set(keys) <= set(metadata[name]), name
    assert metadata[M.META_SESSION]["t_end_ns"] == str(T0 + 2 * DT)
    assert json.loads(metadata[M.META_CALIBRATION]["right.T_tracker_tcp"]) == np.eye(4).tolist()
    (att,) = attachments
    assert (att.name, att.media_type, att.data) == (
        "session.json",
        "application/json",
        session_json,
    )


def test_a_1_0_episode_without_fusion_decisions_still_opens(episode):
    path, _ = episode
    ep = read_episode(path)
    assert M.read_episode_info(path).schema_version == "1.0"
    assert ep.arms and all(arm.fusion is None for arm in ep.arms.values())


def test_read_episode_info(episode):
    path, _ = episode
    info = M.read_episode_info(path)
    assert (info.schema_version, info.software_version) == ("1.0", "0.1.0")
    assert info.channels["/right_gripper/state"] == "umi.GripperState"
    assert info.message_counts["/right_tcp/pose"] == 3 and info.message_counts["/log"] == 1
    assert (info.start_ns, info.end_ns) == (T0, T0 + 2 * DT)
    assert info.attachments == ("session.json",)
    assert info.metadata[M.META_SESSION]["arms"] == "right"


def test_rerun_checks_the_file(episode, tmp_path):
    path, _ = episode
    assert RERUN.exists(), f"rerun CLI not found next to {sys.executable}"
    check = subprocess.run(
        [RERUN, "mcap", "check", path], capture_output=True, text=True, timeout=60
    )
    assert check.returncode == 0, check.stdout + check.stderr
    rrd = tmp_path / "out.rrd"
    conv = subprocess.run(
        [RERUN, "mcap", "convert", path, "-o", rrd], capture_output=True, text=True, timeout=60
    )
    assert conv.returncode == 0 and rrd.stat().st_size > 0, conv.stdout + conv.stderr
    verify = subprocess.run(
        [RERUN, "rrd", "verify", rrd], capture_output=True, text=True, timeout=60
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr
    # Rerun maps the Foxglove types onto its own and reads ours by protobuf reflection.
    printed = subprocess.run(
        [RERUN, "rrd", "print", rrd], capture_output=True, text=True, timeout=60
    )
    assert printed.returncode == 0, printed.stderr
    for column in ("Transform3D:translation", "EncodedImage:blob", "umi.GripperState:message",
                   "umi.TrackingQuality:message", "TextLog:text"):  # fmt: skip
        assert column in printed.stdout, column


def test_refuses_another_major_version(tmp_path):
    path = tmp_path / "future.mcap"
    write_episode(path, schema_version="2.0")
    with pytest.raises(SchemaVersionError) as info:
        M.read_episode_info(path)
    msg = str(info.value)
    assert str(path) in msg and "2.0" in msg and EPISODE_MCAP in msg
    minor = tmp_path / "minor.mcap"
    write_episode(minor, schema_version="1.4")
    assert M.read_episode_info(minor).schema_version == "1.4"


def test_refuses_file_without_software_metadata(tmp_path):
    path = tmp_path / "anon.mcap"
    write_episode(path, software=False)
    with pytest.raises(SchemaVersionError, match="no schema_version"):
        M.read_episode_info(path)
