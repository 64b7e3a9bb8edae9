"""Raw session CSV readers and writers: round trips, malformed rows, header problems, a long log."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from schemas.problems import Problem
from schemas.raw_logs import (
    OPENVR_3X4_COLUMNS,
    POS_QUAT_WXYZ_COLUMNS,
    POS_QUAT_XYZW_COLUMNS,
    TrackingResult,
    read_encoder_csv,
    read_events_csv,
    read_timestamps_csv,
    read_tracker_log,
    write_encoder_csv,
    write_events_csv,
    write_timestamps_csv,
    write_tracker_log,
)

T0 = 1_700_000_000_000_000_000
HYP = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def find(problems: list[Problem], where: str, field: str, text: str) -> Problem:
    hits = [p for p in problems if p.where == where and p.field == field and text in p.message]
    assert hits, f"no problem at {where} / {field!r} with {text!r} in:\n" + "\n".join(
        map(str, problems)
    )
    return hits[0]


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    R = Rotation.random(n, random_state=seed).as_matrix() if n else np.zeros((0, 3, 3))
    return make_T(R, np.random.default_rng(seed).uniform(-3, 3, (n, 3)))


def tracker_text(rows: list[str], header=OPENVR_3X4_COLUMNS) -> str:
    return "\n".join([",".join(header), *rows]) + "\n"


def ovr_row(t: int, T: np.ndarray | None = None, flags: str = "1,1,200") -> str:
    T = np.eye(4) if T is None else T
    return ",".join([str(t), *(repr(float(v)) for v in T[:3, :4].ravel()), flags])


# --------------------------------------------------------------------------------------------
# Round trips


@HYP
@given(
    n=st.integers(0, 50),
    start=st.integers(-(2**40), 2**40),
    steps=st.lists(st.integers(1, 5), min_size=50, max_size=50),
)
def test_timestamps_round_trip(tmp_path, n, start, steps):
    counter = start + np.cumsum(steps[:n], dtype=np.int64)
    device = counter * 33_333_333
    host = T0 + np.arange(n, dtype=np.int64) * 33_000_000
    path = tmp_path / "ts.csv"
    write_timestamps_csv(path, counter, device, host)
    ts = read_timestamps_csv(path)
    assert ts.problems == []
    np.testing.assert_array_equal(ts.frame_counter, counter)
    np.testing.assert_array_equal(ts.device_time_ns, device)
    np.testing.assert_array_equal(ts.host_time_ns, host)
    np.testing.assert_array_equal(ts.frame_index, np.arange(n))
    np.testing.assert_array_equal(ts.line, np.arange(n) + 2)
    assert ts.frame_counter.dtype == np.int64 and ts.n_data_rows == n
    assert ts.n_lost_frames == int(np.sum(np.array(steps[1:n], dtype=np.int64) - 1))
    assert not ts.not_increasing.any()


quaternions = hnp.arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


@HYP
@given(
    quats=st.lists(quaternions, min_size=1, max_size=20),
    data=st.data(),
    fmt=st.sampled_from([("openvr_3x4", "wxyz"), ("pos_quat", "wxyz"), ("pos_quat", "xyzw")]),
)
def test_tracker_round_trip(tmp_path, quats, data, fmt):
    n = len(quats)
    R = Rotation.from_quat(np.array(quats)).as_matrix()
    p = data.draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(-100, 100)))
    T = make_T(R, p)
    host = np.array(data.draw(st.lists(st.integers(0, 2**62), min_size=n, max_size=n)))
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    connected = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    result = np.array(
        data.draw(st.lists(st.sampled_from(list(TrackingResult)), min_size=n, max_size=n))
    )
    path = tmp_path / "log.csv"
    write_tracker_log(path, host, T, valid, connected, result, *fmt)
    log = read_tracker_log(path, fmt[0])
    assert log.problems == []
    assert (log.pose_format, log.quat_order) == (fmt[0], None if fmt[0] == "openvr_3x4" else fmt[1])
    np.testing.assert_array_equal(log.host_time_ns, host)
    np.testing.assert_allclose(log.T, T, atol=1e-7, rtol=1e-8)
    np.testing.assert_array_equal(log.pose_valid, valid)
    np.testing.assert_array_equal(log.connected, connected)
    np.testing.assert_array_equal(log.tracking_result, result)
    assert log.tracking_result.dtype == np.int16 and log.T.dtype == np.float64
    assert log.pose_valid.dtype == bool and log.host_time_ns.dtype == np.int64
    np.testing.assert_array_equal(
        log.trustworthy, valid & connected & (result == TrackingResult.Running_OK)
    )
    # The header alone decides the format when session.json is not at hand.
    assert read_tracker_log(path).pose_format == fmt[0]


@pytest.mark.parametrize(
    "quat_order, header", [("wxyz", POS_QUAT_WXYZ_COLUMNS), ("xyzw", POS_QUAT_XYZW_COLUMNS)]
)
def test_pos_quat_header_states_the_order(tmp_path, quat_order, header):
    path = tmp_path / "log.csv"
    T = random_poses(3)
    write_tracker_log(path, [1, 2, 3], T, [1] * 3, [1] * 3, [200] * 3, "pos_quat", quat_order)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(header)
    q_xyzw = Rotation.from_matrix(T[0, :3, :3]).as_quat(canonical=True)
    q_file = np.array([float(v) for v in lines[1].split(",")[4:8]])
    expected = q_xyzw if quat_order == "xyzw" else np.roll(q_xyzw, 1)
    np.testing.assert_allclose(q_file, expected, atol=1e-8)


def test_columns_may_come_in_any_order(tmp_path):
    path = tmp_path / "log.csv"
    T = random_poses(5, seed=3)
    write_tracker_log(path, np.arange(5), T, [1] * 5, [1] * 5, [200] * 5, "pos_quat", "xyzw")
    lines = [ln.split(",") for ln in path.read_text().splitlines()]
    order = np.random.default_rng(0).permutation(len(lines[0]))
    path.write_text("\n".join(",".join(row[i] for i in order) for row in lines) + "\n")
    log = read_tracker_log(path, "pos_quat")
    assert log.problems == []
    np.testing.assert_allclose(log.T, T, atol=1e-7)


def test_events_and_encoder_round_trip(tmp_path):
    events = ["START", "STOP", "START", "ABORT"]
    write_events_csv(tmp_path / "events.csv", T0 + np.arange(4), events)
    ev = read_events_csv(tmp_path / "events.csv")
    assert ev.problems == [] and ev.event.tolist() == events
    np.testing.assert_array_equal(ev.host_time_ns, T0 + np.arange(4))

    width = np.linspace(0, 0.088, 1000) + 1e-12
    write_encoder_csv(tmp_path / "enc.csv", T0 + np.arange(1000) * 10_000_000, width)
    enc = read_encoder_csv(tmp_path / "enc.csv")
    assert enc.problems == [] and len(enc) == 1000
    np.testing.assert_allclose(enc.width_m, width, rtol=1e-8, atol=0)
    assert enc.width_m.dtype == np.float64


def test_invalid_poses_round_trip_as_nan(tmp_path):
    """OpenVR leaves zeros in invalid poses: they are kept (pose_valid=0) with a NaN pose."""
    T = random_poses(4)
    T[1] = 0.0
    T[2] = np.nan
    valid = [1, 0, 0, 1]
    for fmt in ("openvr_3x4", "pos_quat"):
        path = tmp_path / f"{fmt}.csv"
        write_tracker_log(path, [1, 2, 3, 4], T, valid, [1] * 4, [200, 1, 1, 200], fmt)
        log = read_tracker_log(path, fmt)
        assert log.problems == [] and len(log) == 4
        assert np.isnan(log.T[1:3]).all()
        np.testing.assert_allclose(log.T[[0, 3]], T[[0, 3]], atol=1e-7)


def test_writers_are_deterministic_and_atomic(tmp_path):
    path = tmp_path / "sub" / "log.csv"
    T = random_poses(100, seed=5)
    args = (np.arange(100), T, np.ones(100, bool), np.ones(100, bool), np.full(100, 200))
    write_tracker_log(path, *args, "pos_quat")
    first = path.read_bytes()
    write_tracker_log(path, *args, "pos_quat")
    assert path.read_bytes() == first
    assert sorted(p.name for p in path.parent.iterdir()) == ["log.csv"]  # no temp file left
    write_timestamps_csv(tmp_path / "ts.csv", [], [], [])
    assert (tmp_path / "ts.csv").read_text() == "frame_counter,device_time_ns,host_time_ns\n"


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "events.csv"
    write_events_csv(path, [1], ["START"])
    before = path.read_bytes()
    with pytest.raises(ValueError, match="unknown event"):
        write_events_csv(path, [1, 2], ["START", "PAUSE"])
    assert path.read_bytes() == before


def test_writer_input_errors(tmp_path):
    p = tmp_path / "x.csv"
    with pytest.raises(ValueError, match="shape"):
        write_tracker_log(p, [1, 2], np.eye(4)[None], [1, 1], [1, 1], [200, 200])
    with pytest.raises(ValueError, match="unknown tracking_result"):
        write_tracker_log(p, [1], np.eye(4)[None], [1], [1], [250])
    with pytest.raises(ValueError, match="pose_format"):
        write_tracker_log(p, [1], np.eye(4)[None], [1], [1], [200], pose_format="euler")
    with pytest.raises(ValueError, match="quat_order"):
        write_tracker_log(p, [1], np.eye(4)[None], [1], [1], [200], "pos_quat", "wxzy")
    with pytest.raises(ValueError, match="integers"):
        write_timestamps_csv(p, [1.5], [1], [1])
    with pytest.raises(ValueError, match="expected 2"):
        write_timestamps_csv(p, [1, 2], [1], [1, 2])
    with pytest.raises(ValueError, match="width_m"):
        write_encoder_csv(p, [1, 2], [0.1])
    assert not p.exists()


# --------------------------------------------------------------------------------------------
# Malformed rows: reported with line and column, dropped, good rows kept


def test_malformed_tracker_rows(tmp_path):
    bad_R = np.eye(4)
    bad_R[0, 0] = 1.5
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    nan_row = ovr_row(T0 + 4).split(",")
    nan_row[4] = "nan"  # m03
    rows = [
        ovr_row(T0 + 0),  # line 2: good
        ovr_row(T0 + 1)[:-4],  # line 3: a column short
        ovr_row(T0 + 2).replace(str(T0 + 2), "12:00:01"),  # line 4: text in host_time_ns
        ",".join(nan_row),  # line 5: NaN in a valid pose
        ovr_row(T0 + 5, flags="2,1,200"),  # line 6: bad flag
        ovr_row(T0 + 6, flags="1,yes,200"),  # line 7: bad flag
        ovr_row(T0 + 7, flags="1,1,250"),  # line 8: unknown tracking_result
        ovr_row(T0 + 8, bad_R),  # line 9: not orthonormal
        ovr_row(T0 + 9, reflect),  # line 10: a reflection
        ovr_row(T0 + 10, flags="0,1,1").replace("1.0", "inf", 1),  # line 11: invalid, kept
        ovr_row(T0 + 11),  # line 12: good
        ovr_row(T0 + 12).replace(",0.0,", ",,", 1),  # line 13: empty value
    ]
    path = tmp_path / "log.csv"
    path.write_text(tracker_text(rows))
    log = read_tracker_log(path, "openvr_3x4")
    pr = log.problems
    find(pr, "line 3", "", "expected 16 comma-separated values (as the header at line 1), got 15")
    find(pr, "line 4", "host_time_ns", "expected an integer, got '12:00:01'")
    find(pr, "line 5", "m03", "NaN/inf in the pose of a row with pose_valid=1")
    find(pr, "line 6", "pose_valid", "expected 0 or 1, got 2")
    find(pr, "line 7", "connected", "expected 0 or 1, got 'yes'")
    find(pr, "line 8", "tracking_result", "unknown tracking_result 250")
    find(pr, "line 9", "m00..m22", "not orthonormal")
    find(pr, "line 10", "m00..m22", "det = -1")
    find(pr, "line 13", "m01", "expected a number, got an empty value")
    assert len(pr) == 9
    assert all(p.file == str(path) for p in pr)
    assert [p.where for p in pr] == sorted((p.where for p in pr), key=lambda w: int(w.split()[1]))
    np.testing.assert_array_equal(log.line, [2, 11, 12])
    np.testing.assert_array_equal(log.host_time_ns, T0 + np.array([0, 10, 11]))
    assert np.isnan(log.T[1]).all() and not log.pose_valid[1]
    np.testing.assert_array_equal(log.T[2], np.eye(4))


def test_malformed_pos_quat_rows(tmp_path):
    header = POS_QUAT_WXYZ_COLUMNS
    rows = [
        f"{T0},0.1,0.2,0.3,1,0,0,0,1,1,200",  # good
        f"{T0 + 1},0.1,0.2,0.3,0.5,0,0,0,1,1,200",  # norm 0.5
        f"{T0 + 2},0.1,0.2,0.3,0,0,0,0,0,0,1",  # invalid zero quaternion: kept
        f"{T0 + 3},0.1,NaN,0.3,1,0,0,0,1,1,200",  # NaN position
        f"{T0 + 4},0.1,0.2,0.3,0.7071068,0,0.7071068,0,1,1,300",  # good, rotation-only fallback
    ]
    path = tmp_path / "log.csv"
    path.write_text(tracker_text(rows, header))
    log = read_tracker_log(path, "pos_quat")
    assert log.quat_order == "wxyz"
    find(log.problems, "line 3", "qw,qx,qy,qz", "quaternion norm is 0.5")
    find(log.problems, "line 5", "y_m", "NaN/inf")
    assert len(log.problems) == 2
    np.testing.assert_array_equal(log.line, [2, 4, 6])
    assert np.isnan(log.T[1]).all()
    np.testing.assert_allclose(
        log.T[2, :3, :3], Rotation.from_euler("y", 90, degrees=True).as_matrix(), atol=1e-6
    )
    assert log.tracking_result[2] == TrackingResult.Fallback_RotationOnly


def test_comments_blank_lines_crlf_and_bom(tmp_path):
    lines = ["\ufeff# recorded by rig 7", "", "host_time_ns,event", "# operator pressed",
             "12,START", "", "  ", "15,STOP"]  # fmt: skip
    text = "\r\n".join(lines) + "\r\n"
    path = tmp_path / "events.csv"
    path.write_bytes(text.encode())
    ev = read_events_csv(path)
    assert ev.problems == []
    np.testing.assert_array_equal(ev.line, [5, 8])
    assert ev.event.tolist() == ["START", "STOP"]


def test_duplicate_and_out_of_order_timestamps_are_kept_and_counted(tmp_path):
    t = T0 + np.array([0, 5, 5, 10, 7, 7, 20, 15])
    n = len(t)
    path = tmp_path / "log.csv"
    write_tracker_log(path, t, random_poses(n), [1] * n, [1] * n, [200] * n)
    log = read_tracker_log(path, "openvr_3x4")
    assert log.problems == [] and len(log) == n
    np.testing.assert_array_equal(log.host_time_ns, t)
    assert (log.n_duplicate_ts, log.n_out_of_order) == (2, 2)
    write_encoder_csv(tmp_path / "enc.csv", t, np.full(n, 0.04))
    enc = read_encoder_csv(tmp_path / "enc.csv")
    assert (len(enc), enc.n_duplicate_ts, enc.n_out_of_order) == (n, 2, 2)


def test_timestamps_not_increasing_are_kept_and_flagged(tmp_path):
    rows = ["frame_counter,device_time_ns,host_time_ns",
            "10,1000,5000",
            "11,2000,6000",
            "11,3000,7000",  # line 4: repeated counter
            "x,4000,8000",  # line 5: dropped, but it was a frame of the video
            "14,2500,9000",  # line 6: device clock went back; 1 frame lost before it
            "15,5000,10000"]  # fmt: skip
    path = tmp_path / "ts.csv"
    path.write_text("\n".join(rows) + "\n")
    ts = read_timestamps_csv(path)
    p = find(ts.problems, "line 4", "frame_counter", "must strictly increase: 11 follows 11")
    assert "(line 3)" in p.message
    find(ts.problems, "line 5", "frame_counter", "expected an integer, got 'x'")
    find(ts.problems, "line 6", "device_time_ns", "2500 follows 3000 (line 4)")
    assert len(ts.problems) == 3
    np.testing.assert_array_equal(ts.line, [2, 3, 4, 6, 7])
    np.testing.assert_array_equal(ts.frame_index, [0, 1, 2, 4, 5])
    np.testing.assert_array_equal(ts.not_increasing, [False, False, True, True, False])
    assert ts.n_data_rows == 6 and ts.n_lost_frames == 1


def test_bad_events_and_encoder_rows(tmp_path):
    (tmp_path / "ev.csv").write_text("host_time_ns,event\n1,START\n2,start\n3,STOP,extra\n4,STOP\n")
    ev = read_events_csv(tmp_path / "ev.csv")
    find(ev.problems, "line 3", "event", "unknown event 'start'")
    find(ev.problems, "line 4", "", "expected 2 comma-separated values")
    np.testing.assert_array_equal(ev.line, [2, 5])

    (tmp_path / "enc.csv").write_text(
        "width_m,host_time_ns\n0.01,1\nnan,2\n0.02,3.5\ninf,4\n0.03,5\n"
    )
    enc = read_encoder_csv(tmp_path / "enc.csv")
    find(enc.problems, "line 3", "width_m", "finite")
    find(enc.problems, "line 4", "host_time_ns", "expected an integer, got '3.5'")
    find(enc.problems, "line 5", "width_m", "finite")
    np.testing.assert_array_equal(enc.line, [2, 6])
    np.testing.assert_array_equal(enc.width_m, [0.01, 0.03])


# --------------------------------------------------------------------------------------------
# Header and file problems: no rows


def test_header_problems(tmp_path):
    path = tmp_path / "f.csv"
    path.write_text("1,START\n2,STOP\n")
    ev = read_events_csv(path)
    (p,) = ev.problems
    assert (p.where, p.field) == ("line 1", "host_time_ns,event")
    assert "missing column(s)" in p.message and "no header row" in p.message
    assert len(ev) == 0

    path.write_text("# only a comment\n\n")
    (p,) = read_timestamps_csv(path).problems
    assert "no header row" in p.message

    path.write_text("host_time_ns,width_m,width_m\n1,0.1,0.2\n")
    (p,) = read_encoder_csv(path).problems
    assert p.field == "width_m" and "twice" in p.message

    path.write_text("frame_counter,device_time,host_time_ns\n1,2,3\n")
    ts = read_timestamps_csv(path)
    find(ts.problems, "line 1", "device_time_ns", "missing column(s) device_time_ns")
    assert len(ts) == 0 and ts.n_data_rows == 1


def test_tracker_header_must_match_pose_format(tmp_path):
    path = tmp_path / "log.csv"
    write_tracker_log(path, [1], np.eye(4)[None], [1], [1], [200], "pos_quat", "xyzw")
    log = read_tracker_log(path, "openvr_3x4")
    (p,) = log.problems
    assert p.where == "line 1"
    assert "header has pos_quat columns but session.json says pose_format 'openvr_3x4'" in p.message
    assert len(log) == 0

    path.write_text("host_time_ns,x_m,y_m,z_m,qx,qy,qz,pose_valid,connected,tracking_result\n")
    find(read_tracker_log(path, "pos_quat").problems, "line 1", "qw", "missing column(s) qw")
    path.write_text("host_time_ns,a,b\n1,2,3\n")
    (p,) = read_tracker_log(path).problems
    assert "neither openvr_3x4" in p.message
    with pytest.raises(ValueError, match="pose_format"):
        read_tracker_log(path, "quat")


def test_unreadable_files(tmp_path):
    (p,) = read_tracker_log(tmp_path / "missing.csv", "openvr_3x4").problems
    assert "cannot read file" in p.message
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"host_time_ns,event\n1,START\n2,ST\xd6P\n")
    ev = read_events_csv(path)
    find(ev.problems, "line 3", "", "not valid UTF-8")
    find(ev.problems, "line 3", "event", "unknown event")
    np.testing.assert_array_equal(ev.line, [2])


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    lines=st.lists(
        st.lists(st.sampled_from(["1", "0", "200", "nan", "x", "", " ", "-1e3", "#", "1.5"]),
                 min_size=1, max_size=17).map(",".join),
        max_size=8,
    ),
    header=st.sampled_from([OPENVR_3X4_COLUMNS, POS_QUAT_WXYZ_COLUMNS, ("host_time_ns", "event")]),
)  # fmt: skip
def test_readers_never_raise_on_garbage(tmp_path, lines, header):
    path = tmp_path / "g.csv"
    path.write_text("\n".join([",".join(header), *lines]))
    for reader in (read_tracker_log, read_timestamps_csv, read_events_csv, read_encoder_csv):
        result = reader(path)
        assert all(isinstance(p, Problem) for p in result.problems)
        assert len(result.line) == len(result.host_time_ns)


# --------------------------------------------------------------------------------------------
# A long log


def test_100k_rows_write_and_read(tmp_path):
    n = 100_000
    T = random_poses(n, seed=1)
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    ok = np.ones(n, dtype=bool)
    path = tmp_path / "big.csv"
    write_tracker_log(path, t, T, ok, ok, np.full(n, 200))
    log = read_tracker_log(path, "openvr_3x4")
    assert len(log) == n and log.problems == []
    np.testing.assert_array_equal(log.host_time_ns, t)


def _regular_rows(n: int = 30, lost_after: int = 20) -> list[list[int]]:
    """``n`` frames at 30 Hz on the device clock; two frames lost on the rig after ``lost_after``."""
    rows, counter = [], 500
    for i in range(n):
        counter += 1 if i else 0
        if i == lost_after + 1:
            counter += 2
        device = 7_000_000 + (counter - 500) * 33_333_333
        rows.append([counter, device, device + 1_000_000_000])
    return rows


def _write_rows(path, rows) -> None:
    lines = ["frame_counter,device_time_ns,host_time_ns"]
    lines += [r if isinstance(r, str) else ",".join(map(str, r)) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def test_a_counter_its_neighbours_and_device_clock_contradict_is_one_bad_row(tmp_path):
    rows = _regular_rows()
    rows[10][0] -= 400  # line 12
    _write_rows(tmp_path / "ts.csv", rows)
    ts = read_timestamps_csv(tmp_path / "ts.csv")
    assert ts.n_lost_frames == 2  # the real gap only, not 400 more
    assert ts.bad_counter is not None and np.flatnonzero(ts.bad_counter).tolist() == [10]
    (p,) = ts.problems
    assert p.where == "line 12" and "bad counter" in p.message
    assert not ts.not_increasing.any() and ts.bad_counter_frames(30)[10]


@pytest.mark.parametrize(
    "junk", ["garbage,not,numbers", "999999,1,2", "DUPLICATE"], ids=["unparsable", "wild", "dup"]
)
def test_a_row_inserted_between_consecutive_frames_is_no_frame(tmp_path, junk):
    rows = _regular_rows()
    inserted = ",".join(map(str, rows[9])) if junk == "DUPLICATE" else junk
    _write_rows(tmp_path / "ts.csv", rows[:10] + [inserted] + rows[10:])  # line 12
    ts = read_timestamps_csv(tmp_path / "ts.csv")
    assert ts.n_data_rows == 30 and len(ts) == 30 and ts.n_lost_frames == 2
    np.testing.assert_array_equal(ts.frame_index, np.arange(30))  # no row shifted onto a frame
    np.testing.assert_array_equal(ts.frame_counter, [r[0] for r in rows])
    assert any(p.where == "line 12" and "not a frame" in p.message for p in ts.problems)


def test_two_swapped_rows_stay_frames(tmp_path):
    rows = _regular_rows()
    rows[10], rows[11] = rows[11], rows[10]
    _write_rows(tmp_path / "ts.csv", rows)
    ts = read_timestamps_csv(tmp_path / "ts.csv")
    assert ts.n_data_rows == 30 and not ts.bad_counter.any()
    assert ts.not_increasing[11] and not any("not a frame" in p.message for p in ts.problems)
