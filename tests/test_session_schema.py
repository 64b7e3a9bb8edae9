"""session.json: JSON Schema, semantic checks, loading, and whole-directory validation."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import make_session_doc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

from schemas.problems import Problem, ValidationError
from schemas.raw_logs import write_tracker_log
from schemas.session import (
    SCHEMA_PATH,
    calibration_hash,
    load_session,
    session_schema,
    validate_session_dir,
    validate_session_json,
)
from schemas.versioning import SchemaVersionError


def write_doc(session_dir: Path, doc: dict) -> None:
    (session_dir / "session.json").write_text(json.dumps(doc, indent=2), encoding="utf-8")


def find(problems: list[Problem], where: str, field: str, text: str) -> Problem:
    """The one problem at ``where``/``field`` whose message contains ``text``."""
    hits = [p for p in problems if p.where == where and p.field == field and text in p.message]
    assert hits, f"no problem at {where} / {field!r} with {text!r} in:\n" + "\n".join(
        map(str, problems)
    )
    return hits[0]


def check(doc: dict, session_dir: Path | None = None) -> list[Problem]:
    return validate_session_json(doc, "session.json", session_dir)


# --------------------------------------------------------------------------------------------
# The valid session


def test_schema_is_valid_draft_2020_12():
    Draft202012Validator.check_schema(session_schema())
    assert json.loads(SCHEMA_PATH.read_text())["$schema"].endswith("2020-12/schema")


def test_valid_session_dir_has_no_problems(valid_session_dir):
    assert validate_session_dir(valid_session_dir) == []
    doc = load_session(valid_session_dir)
    assert doc["session_id"] == "test-session_0001"


def test_valid_doc_passes_plain_jsonschema(valid_session_doc):
    errors = list(Draft202012Validator(session_schema()).iter_errors(valid_session_doc))
    assert errors == []


def test_minimal_doc_without_optional_fields_is_valid(valid_session_doc):
    doc = valid_session_doc
    for key in ("recorded_at_utc", "events_file", "clock_offsets"):
        del doc[key]
    del doc["task"]["objects"]
    for cam in doc["cameras"]:
        del cam["model"], cam["exposure_s"]
    for tr in doc["trackers"]:
        tr.get("extrinsics", {}).pop("residual_mm", None)
    del doc["grippers"][0]["width_calibration"]
    assert check(doc) == []


def test_single_gripper_session_is_valid(valid_session_doc):
    doc = valid_session_doc
    doc["cameras"] = doc["cameras"][:1]
    doc["grippers"] = doc["grippers"][:1]
    doc["trackers"] = [t for t in doc["trackers"] if t["role"] != "left_gripper"]
    assert check(doc) == []


def test_spare_role_may_repeat(valid_session_doc):
    extra = dict(valid_session_doc["trackers"][3], serial="LHR-00000001", pose_log="t/x.csv")
    valid_session_doc["trackers"].append(extra)
    assert check(valid_session_doc) == []


# --------------------------------------------------------------------------------------------
# JSON Schema errors


def test_missing_field(valid_session_doc):
    del valid_session_doc["task"]["family"]
    del valid_session_doc["site"]
    problems = check(valid_session_doc)
    find(problems, "$.task.family", "family", "required field is missing")
    find(problems, "$.site", "site", "required field is missing")
    assert len(problems) == 2


def test_bad_enum(valid_session_doc):
    valid_session_doc["trackers"][1]["role"] = "head"
    valid_session_doc["task"]["family"] = "cooking"
    problems = check(valid_session_doc)
    p = find(problems, "$.trackers[1].role", "role", '"head" is not one of')
    assert "static_reference" in p.message
    find(problems, "$.task.family", "family", '"cooking" is not one of')


def test_bad_type_and_bounds(valid_session_doc):
    cam = valid_session_doc["cameras"][0]
    cam["fps_nominal"] = "30"
    cam["intrinsics"]["width"] = 1440.5
    cam["intrinsics"]["fx"] = 0
    valid_session_doc["grippers"][0]["tag_ids"] = [0, 50]
    problems = check(valid_session_doc)
    find(problems, "$.cameras[0].fps_nominal", "fps_nominal", 'expected number, got string "30"')
    find(problems, "$.cameras[0].intrinsics.width", "width", "expected integer")
    find(problems, "$.cameras[0].intrinsics.fx", "fx", "must be > 0")
    find(problems, "$.grippers[0].tag_ids[1]", "tag_ids", "must be <= 49")


def test_tag_ids_must_be_a_pair(valid_session_doc):
    valid_session_doc["grippers"][0]["tag_ids"] = [0, 1, 2]
    find(check(valid_session_doc), "$.grippers[0].tag_ids", "tag_ids", "at most 2 item(s)")


def test_matrix_shape(valid_session_doc):
    ext = valid_session_doc["trackers"][0]["extrinsics"]
    ext["T_tracker_tcp"] = ext["T_tracker_tcp"][:3]
    ext["T_tracker_camera"][1] = [1, 0, 0]
    problems = check(valid_session_doc)
    where = "$.trackers[0].extrinsics"
    find(problems, f"{where}.T_tracker_tcp", "T_tracker_tcp", "at least 4 item(s), got 3")
    find(problems, f"{where}.T_tracker_camera[1]", "T_tracker_camera", "at least 4 item(s)")


def test_patterns(valid_session_doc):
    valid_session_doc["session_id"] = "bad id!"
    valid_session_doc["trackers"][0]["serial"] = "LHR 1A2B"
    valid_session_doc["trackers"][1]["extrinsics"]["calibration_hash"] = "md5:abc"
    problems = check(valid_session_doc)
    find(problems, "$.session_id", "session_id", "does not match the pattern")
    find(problems, "$.trackers[0].serial", "serial", "does not match the pattern")
    find(
        problems,
        "$.trackers[1].extrinsics.calibration_hash",
        "calibration_hash",
        "^sha256:[0-9a-f]{64}$",
    )
    # A malformed hash is not also reported as a mismatch.
    assert not any("does not match the matrices" in p.message for p in problems)


def test_distortion_length_follows_model(valid_session_doc):
    intr = valid_session_doc["cameras"][0]["intrinsics"]
    intr["distortion"] = [0.1, 0.0, 0.0, 0.0]
    find(check(valid_session_doc), "$.cameras[0].intrinsics.distortion", "distortion", "at least 5")
    intr["distortion_model"] = "fisheye"
    assert check(valid_session_doc) == []
    intr["distortion_model"] = "none"
    problems = check(valid_session_doc)
    p = find(problems, "$.cameras[0].intrinsics.distortion[0]", "distortion", "expected 0")
    assert "distortion_model 'none'" in p.message
    intr["distortion"] = []
    assert check(valid_session_doc) == []


def test_unknown_field_rejected_for_known_minor(valid_session_doc):
    valid_session_doc["trackers"][0]["colour"] = "red"
    valid_session_doc["notes"] = "x"
    problems = check(valid_session_doc)
    find(problems, "$.trackers[0].colour", "colour", "unknown field")
    find(problems, "$.notes", "notes", "unknown field")
    assert len(problems) == 2


def test_unknown_field_tolerated_for_newer_minor(valid_session_doc):
    valid_session_doc["schema_version"] = "1.7"
    valid_session_doc["trackers"][0]["colour"] = "red"
    assert check(valid_session_doc) == []


def test_nan_in_json_is_reported(valid_session_dir):
    text = (valid_session_dir / "session.json").read_text()
    text = text.replace('"residual_mm": 1.2', '"residual_mm": NaN', 1)
    text = text.replace('"site": "home-0007"', '"site": Infinity', 1)
    (valid_session_dir / "session.json").write_text(text)
    problems = validate_session_dir(valid_session_dir)
    find(problems, "$.trackers[0].extrinsics.residual_mm", "residual_mm", "NaN is not valid JSON")
    find(problems, "$.site", "site", "Infinity is not valid JSON")
    assert len(problems) == 2


def test_odd_keys_are_quoted_in_paths(valid_session_doc):
    valid_session_doc["clock_offsets"]["no such.cam"] = {"offset_ns": 1, "source": "calibrated"}
    problems = check(valid_session_doc)
    find(problems, '$.clock_offsets["no such.cam"]', "no such.cam", "no camera is named")
    find(problems, "$.clock_offsets", "clock_offsets", "does not match")


# --------------------------------------------------------------------------------------------
# Semantic checks


def test_duplicate_serials_names_and_sides(valid_session_doc):
    doc = valid_session_doc
    doc["trackers"][2]["serial"] = doc["trackers"][0]["serial"]
    doc["cameras"][1]["serial"] = doc["cameras"][0]["serial"]
    doc["cameras"][1]["name"] = "right_camera"
    problems = check(doc)
    p = find(problems, "$.trackers[2].serial", "serial", "duplicate tracker serial 'LHR-1A2B3C4D'")
    assert "$.trackers[0].serial" in p.message
    find(problems, "$.cameras[1].serial", "serial", "duplicate camera serial")
    find(problems, "$.cameras[1].name", "name", "duplicate camera name")


def test_duplicate_camera_side(valid_session_doc):
    valid_session_doc["cameras"][1]["side"] = "right"
    problems = check(valid_session_doc)
    find(problems, "$.cameras[1].side", "side", "duplicate camera side 'right'")
    find(problems, "$.cameras", "cameras", "side 'left' lacks a camera")


def test_duplicate_role(valid_session_doc):
    valid_session_doc["trackers"][3]["role"] = "static_reference"
    p = find(check(valid_session_doc), "$.trackers[3].role", "role", "taken twice")
    assert "$.trackers[2].role" in p.message


def test_gripper_side_needs_camera_tracker_and_gripper_entry(valid_session_doc):
    doc = valid_session_doc
    doc["trackers"] = [t for t in doc["trackers"] if t["role"] != "left_gripper"]
    problems = check(doc)
    p = find(problems, "$.trackers", "trackers", "side 'left' lacks a tracker with role")
    assert "$.cameras[1]" in p.message and "$.grippers[1]" in p.message

    doc = make_session_doc()
    doc["grippers"] = doc["grippers"][:1]
    find(check(doc), "$.grippers", "grippers", "side 'left' lacks a grippers[] entry")


def test_gripper_tracker_needs_extrinsics(valid_session_doc):
    del valid_session_doc["trackers"][1]["extrinsics"]
    problems = check(valid_session_doc)
    find(problems, "$.trackers[1].extrinsics", "extrinsics", "role 'left_gripper' needs extrinsics")
    assert len(problems) == 1


def test_wrong_calibration_hash(valid_session_doc):
    ext = valid_session_doc["trackers"][0]["extrinsics"]
    good = ext["calibration_hash"]
    ext["T_tracker_tcp"][0][3] += 0.001  # moved the TCP by a mm, forgot to re-hash
    p = find(
        check(valid_session_doc),
        "$.trackers[0].extrinsics.calibration_hash",
        "calibration_hash",
        "does not match the matrices",
    )
    assert good in p.message
    assert calibration_hash(ext["T_tracker_tcp"], ext["T_tracker_camera"]) in p.message


@pytest.mark.parametrize(
    "R, text",
    [
        (np.diag([1.0, 1.0, 1.01]), "not orthonormal"),
        (np.diag([1.0, 1.0, -1.0]), "det = -1"),
        (np.zeros((3, 3)), "not orthonormal"),
    ],
)
def test_rotation_must_be_proper(valid_session_doc, R, text):
    ext = valid_session_doc["trackers"][1]["extrinsics"]
    T = np.array(ext["T_tracker_camera"])
    T[:3, :3] = R
    ext["T_tracker_camera"] = T.tolist()
    ext["calibration_hash"] = calibration_hash(ext["T_tracker_tcp"], T)
    problems = check(valid_session_doc)
    find(problems, "$.trackers[1].extrinsics.T_tracker_camera", "T_tracker_camera", text)
    assert len(problems) == 1


def test_rotation_tolerance_forgives_rounding(valid_session_doc):
    ext = valid_session_doc["trackers"][1]["extrinsics"]
    T = np.round(np.array(ext["T_tracker_camera"]), 7)
    ext["T_tracker_camera"] = T.tolist()
    ext["calibration_hash"] = calibration_hash(ext["T_tracker_tcp"], T)
    assert check(valid_session_doc) == []


def test_bottom_row(valid_session_doc):
    ext = valid_session_doc["trackers"][0]["extrinsics"]
    ext["T_tracker_tcp"][3] = [0, 0, 1, 1]
    ext["calibration_hash"] = calibration_hash(ext["T_tracker_tcp"], ext["T_tracker_camera"])
    find(
        check(valid_session_doc),
        "$.trackers[0].extrinsics.T_tracker_tcp",
        "T_tracker_tcp",
        "bottom row must be [0, 0, 0, 1]",
    )


def test_principal_point_inside_image(valid_session_doc):
    valid_session_doc["cameras"][0]["intrinsics"]["cx"] = 1500
    valid_session_doc["cameras"][1]["intrinsics"]["cy"] = -3
    problems = check(valid_session_doc)
    find(problems, "$.cameras[0].intrinsics.cx", "cx", "outside the image (0..1440 px)")
    find(problems, "$.cameras[1].intrinsics.cy", "cy", "outside the image (0..1080 px)")


def test_width_source_needs_its_fields(valid_session_doc):
    del valid_session_doc["grippers"][0]["tag_ids"]
    del valid_session_doc["grippers"][1]["encoder_log"]
    problems = check(valid_session_doc)
    find(problems, "$.grippers[0].tag_ids", "tag_ids", "'finger_tags' needs tag_ids")
    find(problems, "$.grippers[1].encoder_log", "encoder_log", "'encoder' needs encoder_log")


def test_tag_ids_distinct_within_and_across_grippers(valid_session_doc):
    doc = valid_session_doc
    doc["grippers"][0]["tag_ids"] = [3, 3]
    doc["grippers"][1].update(width_source="finger_tags", tag_ids=[3, 7], tag_size_m=0.016)
    problems = check(doc)
    find(problems, "$.grippers[0].tag_ids", "tag_ids", "share id 3")
    find(problems, "$.grippers[1].tag_ids", "tag_ids", "tag id 3 is also used at $.grippers[0]")


def test_width_range_and_calibration_ordered(valid_session_doc):
    g = valid_session_doc["grippers"][0]
    g["width_range_m"] = [0.088, 0.0]
    g["width_calibration"]["tag_distance_at_max_m"] = 0.02
    problems = check(valid_session_doc)
    find(problems, "$.grippers[0].width_range_m", "width_range_m", "min must be < max")
    find(problems, "$.grippers[0].width_calibration", "width_calibration", "no map")


def test_recorded_at_must_be_iso8601(valid_session_doc):
    valid_session_doc["recorded_at_utc"] = "yesterday"
    find(check(valid_session_doc), "$.recorded_at_utc", "recorded_at_utc", "not an ISO 8601")


def test_missing_referenced_file(valid_session_dir):
    (valid_session_dir / "left_camera.mp4").unlink()
    (valid_session_dir / "trackers" / "LHR-0C0D0E0F.csv").unlink()
    problems = validate_session_dir(valid_session_dir)
    find(problems, "$.cameras[1].video_file", "video_file", "'left_camera.mp4' does not exist")
    find(problems, "$.trackers[2].pose_log", "pose_log", "does not exist")
    assert len(problems) == 2
    with pytest.raises(ValidationError) as info:
        load_session(valid_session_dir)
    assert len(info.value.problems) == 2
    assert "left_camera.mp4" in str(info.value)


def test_paths_must_stay_inside_the_session(valid_session_doc):
    valid_session_doc["events_file"] = "../events.csv"
    valid_session_doc["cameras"][0]["video_file"] = "/data/right.mp4"
    problems = check(valid_session_doc)
    find(problems, "$.events_file", "events_file", "relative path inside the session directory")
    find(problems, "$.cameras[0].video_file", "video_file", "relative path inside")


def test_same_file_referenced_twice(valid_session_doc):
    valid_session_doc["trackers"][3]["pose_log"] = valid_session_doc["trackers"][2]["pose_log"]
    find(
        check(valid_session_doc),
        "$.trackers[3].pose_log",
        "pose_log",
        "also referenced at $.trackers[2].pose_log",
    )


def test_clock_offsets_name_cameras(valid_session_doc):
    valid_session_doc["clock_offsets"]["front_camera"] = {"offset_ns": 5, "source": "calibrated"}
    valid_session_doc["clock_offsets"]["right_camera"]["offset_ns"] = 2.5
    problems = check(valid_session_doc)
    find(problems, "$.clock_offsets.front_camera", "front_camera", "no camera is named")
    find(problems, "$.clock_offsets.right_camera.offset_ns", "offset_ns", "expected integer")


def test_many_problems_reported_at_once(valid_session_dir):
    doc = make_session_doc()
    del doc["collector_id"]
    doc["trackers"][1]["role"] = "head"
    doc["trackers"][2]["serial"] = doc["trackers"][0]["serial"]
    doc["trackers"][0]["extrinsics"]["calibration_hash"] = "sha256:" + "0" * 64
    doc["cameras"][0]["intrinsics"]["cx"] = -1
    doc["events_file"] = "no_such_events.csv"
    write_doc(valid_session_dir, doc)
    with pytest.raises(ValidationError) as info:
        load_session(valid_session_dir)
    problems = info.value.problems
    assert len(problems) >= 6
    find(problems, "$.collector_id", "collector_id", "required")
    find(problems, "$.trackers[1].role", "role", "is not one of")
    find(problems, "$.trackers[2].serial", "serial", "duplicate")
    find(problems, "$.trackers[0].extrinsics.calibration_hash", "calibration_hash", "match")
    find(problems, "$.cameras[0].intrinsics.cx", "cx", "outside the image")
    find(problems, "$.events_file", "events_file", "does not exist")
    assert str(problems[0]) in str(info.value)
    assert set(map(str, problems)) <= set(map(str, validate_session_dir(valid_session_dir)))


def test_broken_types_do_not_crash_semantic_checks(valid_session_doc):
    doc = valid_session_doc
    doc["cameras"][0] = "right_camera"
    doc["trackers"][0]["extrinsics"] = [1, 2]
    doc["trackers"][1]["extrinsics"]["T_tracker_tcp"] = "identity"
    doc["grippers"] = {"side": "right"}
    doc["clock_offsets"] = []
    problems = check(doc)
    assert len(problems) >= 5
    find(problems, "$.cameras[0]", "cameras", "expected object")
    find(problems, "$.grippers", "grippers", "expected array")


# --------------------------------------------------------------------------------------------
# Versions and JSON syntax


def test_wrong_major_version(valid_session_dir, valid_session_doc):
    valid_session_doc["schema_version"] = "2.0"
    problems = check(valid_session_doc)
    assert len(problems) == 1
    p = find(problems, "$.schema_version", "schema_version", "2.0")
    assert "1.0" in p.message
    write_doc(valid_session_dir, valid_session_doc)
    with pytest.raises(SchemaVersionError, match=r"2\.0.*1\.0"):
        load_session(valid_session_dir)
    file = str(valid_session_dir / "session.json")
    assert validate_session_dir(valid_session_dir) == [Problem(file, p.where, p.field, p.message)]


def test_missing_or_malformed_version(valid_session_dir, valid_session_doc):
    del valid_session_doc["schema_version"]
    find(check(valid_session_doc), "$.schema_version", "schema_version", "required")
    write_doc(valid_session_dir, valid_session_doc)
    with pytest.raises(SchemaVersionError, match="no schema_version"):
        load_session(valid_session_dir)
    valid_session_doc["schema_version"] = "v1"
    find(check(valid_session_doc), "$.schema_version", "schema_version", "pattern")


def test_json_syntax_error_names_line_and_column(valid_session_dir):
    lines = (valid_session_dir / "session.json").read_text().splitlines()
    n = next(i for i, ln in enumerate(lines) if '"site"' in ln)
    lines[n] = lines[n].replace('"site":', '"site"')  # missing colon
    (valid_session_dir / "session.json").write_text("\n".join(lines))
    with pytest.raises(ValidationError) as info:
        load_session(valid_session_dir)
    (p,) = info.value.problems
    assert p.file.endswith("session.json")
    column = lines[n].index('"home-0007"') + 1  # where the ':' should have been
    assert p.where == f"line {n + 1}, column {column}"
    assert "invalid JSON" in p.message and "':' delimiter" in p.message
    assert validate_session_dir(valid_session_dir) == [p]


def test_session_json_missing_or_not_an_object(tmp_path):
    with pytest.raises(ValidationError, match="session.json not found"):
        load_session(tmp_path)
    assert validate_session_dir(tmp_path / "nope")[0].message == "session directory does not exist"
    (tmp_path / "session.json").write_text("[1, 2]")
    (p,) = validate_session_dir(tmp_path)
    assert p.where == "$" and "must hold an object" in p.message


# --------------------------------------------------------------------------------------------
# Calibration hash


def test_calibration_hash_recipe():
    eye = np.eye(4)
    rows = ",".join(
        "[" + ",".join("1.0" if i == j else "0.0" for j in range(4)) + "]" for i in range(4)
    )
    canonical = '{"T_tracker_camera":[' + rows + '],"T_tracker_tcp":[' + rows + "]}"
    expected = "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()
    assert calibration_hash(eye, eye) == expected
    assert calibration_hash(eye.tolist(), np.eye(4, dtype=int).tolist()) == expected


def test_calibration_hash_is_canonical():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    h = calibration_hash(A, B)
    assert h == calibration_hash(A + 1e-12, B)  # below the 9-decimal rounding
    assert h == calibration_hash(json.loads(json.dumps(A.tolist())), B)
    assert h != calibration_hash(B, A)
    assert h != calibration_hash(A + 1e-6, B)
    Z = np.zeros((4, 4))
    assert calibration_hash(Z, Z) == calibration_hash(-Z, Z - 1e-12)
    with pytest.raises(ValueError, match="4x4"):
        calibration_hash(np.eye(3), B)
    with pytest.raises(ValueError, match="finite"):
        calibration_hash(np.full((4, 4), np.nan), B)


# --------------------------------------------------------------------------------------------
# Whole directory: CSV files and cross-file checks


def test_bad_csv_rows_are_reported_with_lines(valid_session_dir):
    log = valid_session_dir / "trackers" / "LHR-1A2B3C4D.csv"
    lines = log.read_text().splitlines()
    lines[10] = lines[10].replace(",1,1,200", ",1,1,abc")
    log.write_text("\n".join(lines) + "\n")
    ts = valid_session_dir / "left_camera_timestamps.csv"
    lines = ts.read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    ts.write_text("\n".join(lines) + "\n")
    problems = validate_session_dir(valid_session_dir)
    find(problems, "line 11", "tracking_result", "expected an integer, got 'abc'")
    find(problems, "line 7", "frame_counter", "must strictly increase")
    find(problems, "line 7", "device_time_ns", "must strictly increase")
    assert {p.file for p in problems} == {str(log), str(ts)}


def test_pose_format_mismatch(valid_session_dir, valid_session_doc):
    valid_session_doc["trackers"][0]["pose_format"] = "pos_quat"
    write_doc(valid_session_dir, valid_session_doc)
    problems = validate_session_dir(valid_session_dir)
    (p,) = problems
    assert p.where == "line 1"
    assert "header has openvr_3x4 columns but session.json says pose_format 'pos_quat'" in p.message


def test_gripper_tracker_without_trustworthy_pose(valid_session_dir):
    n = 50
    t = 1_700_000_000_000_000_000 + np.arange(n) * 5_000_000
    T = np.tile(np.eye(4), (n, 1, 1))
    ok = np.ones(n, bool)
    path = valid_session_dir / "trackers" / "LHR-1A2B3C4D.csv"
    write_tracker_log(path, t, T, ok, ok, np.full(n, 101))
    (p,) = validate_session_dir(valid_session_dir)
    assert p.file == str(path) and "no trustworthy pose" in p.message


def test_tracker_log_on_another_clock(valid_session_dir):
    n = 50
    t = np.arange(n) * 5_000_000  # seconds since boot, not the host clock
    T = np.tile(np.eye(4), (n, 1, 1))
    ok = np.ones(n, bool)
    path = valid_session_dir / "trackers" / "LHR-5E6F7A8B.csv"
    write_tracker_log(path, t, T, ok, ok, np.full(n, 200), pose_format="pos_quat")
    (p,) = validate_session_dir(valid_session_dir)
    assert p.field == "host_time_ns" and "does not overlap camera 'left_camera'" in p.message


def test_encoder_in_millimetres(valid_session_dir):
    path = valid_session_dir / "left_encoder.csv"
    lines = path.read_text().splitlines()
    lines[3] = lines[3].split(",")[0] + ",44.0"
    path.write_text("\n".join(lines) + "\n")
    (p,) = validate_session_dir(valid_session_dir)
    assert (p.where, p.field) == ("line 4", "width_m") and "outside width_range_m" in p.message


def test_event_sequence(valid_session_dir):
    t0 = 1_700_000_000_000_000_000
    rows = ["host_time_ns,event", f"{t0},STOP", f"{t0 + 1},START", f"{t0 + 2},START",
            f"{t0 + 3},ABORT", f"{t0 + 4},PAUSE", f"{t0 + 5},START"]  # fmt: skip
    (valid_session_dir / "events.csv").write_text("\n".join(rows) + "\n")
    problems = validate_session_dir(valid_session_dir)
    find(problems, "line 2", "event", "STOP with no open episode")
    find(problems, "line 4", "event", "START while the episode started at line 3 is still open")
    find(problems, "line 6", "event", "unknown event 'PAUSE'")
    find(problems, "line 7", "event", "never followed by STOP or ABORT")
    assert len(problems) == 4


def test_empty_timestamps_file(valid_session_dir):
    (valid_session_dir / "right_camera_timestamps.csv").write_text("")
    (p,) = validate_session_dir(valid_session_dir)
    assert "no header row" in p.message


# Random damage to a valid document must be reported, never raised.
_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 3) | st.floats(-2, 2) | st.text(max_size=4),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner, max_size=3)
    ),
    max_leaves=6,
)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


_MISSING = object()


def _child(node, key):
    if isinstance(node, dict) and key in node:
        return node[key]
    if isinstance(node, list) and isinstance(key, int) and key < len(node):
        return node[key]
    return _MISSING


_ALL_PATHS = [p for p in _paths(make_session_doc()) if p]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(_ALL_PATHS), _json_values), min_size=1, max_size=4))
def test_random_damage_never_raises(edits):
    doc = make_session_doc()
    for path, value in edits:
        node = doc
        for key in path[:-1]:
            node = _child(node, key)
        if _child(node, path[-1]) is not _MISSING:
            node[path[-1]] = value
    problems = validate_session_json(doc, "session.json", None)
    assert all(isinstance(p, Problem) for p in problems)


# --------------------------------------------------------------------------------------------
# Purpose: a calibration recording has no extrinsics yet


def test_calibration_recording_needs_no_extrinsics(valid_session_dir, valid_session_doc):
    doc = valid_session_doc
    doc["purpose"] = "calibration"
    for tr in doc["trackers"]:
        tr.pop("extrinsics", None)
    assert check(doc) == []
    write_doc(valid_session_dir, doc)
    assert validate_session_dir(valid_session_dir) == []
    assert load_session(valid_session_dir)["purpose"] == "calibration"


@pytest.mark.parametrize("purpose", [None, "demonstration"])
def test_demonstration_still_needs_extrinsics(valid_session_doc, purpose):
    doc = valid_session_doc
    if purpose is not None:
        doc["purpose"] = purpose
    assert check(doc) == []
    del doc["trackers"][0]["extrinsics"]
    find(check(doc), "$.trackers[0].extrinsics", "extrinsics", "role 'right_gripper' needs")


def test_calibration_recording_extrinsics_are_still_checked(valid_session_doc):
    doc = valid_session_doc
    doc["purpose"] = "calibration"
    doc["trackers"][0]["extrinsics"]["calibration_hash"] = "sha256:" + "0" * 64
    find(check(doc), "$.trackers[0].extrinsics.calibration_hash", "calibration_hash", "match")


def test_unknown_purpose(valid_session_doc):
    valid_session_doc["purpose"] = "practice"
    p = find(check(valid_session_doc), "$.purpose", "purpose", '"practice" is not one of')
    assert '"calibration"' in p.message
