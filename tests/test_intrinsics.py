"""schemas.intrinsics: session.json intrinsics as one type (K, distortion, undistortion)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from schemas.intrinsics import Intrinsics, IntrinsicsError, metadata_key

DOC = {
    "width": 640,
    "height": 480,
    "fx": 400.0,
    "fy": 410.0,
    "cx": 319.5,
    "cy": 239.5,
    "distortion_model": "plumb_bob",
    "distortion": [-0.1, 0.01, 0.001, -0.002, 0.0],
}


def test_json_round_trip_and_K():
    intr = Intrinsics.from_session_json(DOC)
    assert intr.to_json() == DOC
    assert list(intr.to_json()) == list(DOC)  # the schema's field order, for stable files
    np.testing.assert_array_equal(intr.K, [[400, 0, 319.5], [0, 410, 239.5], [0, 0, 1]])
    assert intr.dist.shape == (5,) and intr.distorted


def test_from_metadata_reads_the_mcap_copy():
    calib = {metadata_key("right_camera"): json.dumps(DOC)}
    assert Intrinsics.from_metadata(calib, "right_camera") == Intrinsics.from_json(DOC)
    with pytest.raises(IntrinsicsError, match="no left_camera.intrinsics"):
        Intrinsics.from_metadata(calib, "left_camera")
    with pytest.raises(IntrinsicsError, match="right_camera.intrinsics: not JSON"):
        Intrinsics.from_metadata({metadata_key("right_camera"): "{"}, "right_camera")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"fx": None}, "fx: None is not float"),
        ({"distortion": "abc"}, "distortion: 'abc' is not a list"),
        ({"distortion_model": "rational"}, "distortion_model: 'rational'"),
        ({"distortion_model": "fisheye"}, "fisheye takes 4 coefficients, got 5"),
        ({"distortion_model": "none"}, "'none' takes no distortion"),
        ({"fy": -1.0}, "fx, fy: focal lengths must be positive"),
        ({"width": 0}, "width, height"),
    ],
)
def test_bad_intrinsics_name_where_and_the_field(change, message):
    with pytest.raises(IntrinsicsError, match=message) as info:
        Intrinsics.from_json({**DOC, **change}, "cameras[0]")
    assert str(info.value).startswith("cameras[0]: ")
    doc = {k: v for k, v in DOC.items() if k != "cy"}
    with pytest.raises(IntrinsicsError, match="cameras\\[0\\]: missing field 'cy'"):
        Intrinsics.from_json(doc, "cameras[0]")


@pytest.mark.parametrize("model", ["plumb_bob", "fisheye"])
def test_undistort_points_inverts_opencv_projection(model):
    d = DOC["distortion"] if model == "plumb_bob" else [0.05, -0.02, 0.003, -0.001]
    intr = Intrinsics.from_json({**DOC, "distortion_model": model, "distortion": d})
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)])
    r = t = np.zeros(3)
    if model == "fisheye":
        px = cv2.fisheye.projectPoints(xyz.reshape(-1, 1, 3), r, t, intr.K, intr.dist)[0]
    else:
        px = cv2.projectPoints(xyz, r, t, intr.K, intr.dist)[0]
    px = px.reshape(-1, 2)
    np.testing.assert_allclose(intr.undistort_points(px, normalised=True), xyz[:, :2], atol=1e-7)
    ideal = xyz[:, :2] * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    np.testing.assert_allclose(intr.undistort_points(px), ideal, atol=1e-4)


def test_undistorted_camera_is_the_pinhole():
    intr = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    px = np.array([[0.0, 0.0], [63.0, 47.0]])
    np.testing.assert_array_equal(intr.undistort_points(px), px)
    np.testing.assert_allclose(
        intr.undistort_points(px, normalised=True), [[-0.63, -0.47], [0.63, 0.47]]
    )
    half = intr.scaled(0.5)
    assert (half.width, half.height, half.fx, half.cx) == (32, 24, 25.0, 15.5)
