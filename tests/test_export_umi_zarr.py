"""umi export umi-zarr: a UMI replay buffer written from real episodes, read back with zarr.

The episodes are simulated and ingested once (a 0.2-minute bimanual session at 320x240). Each
test reads the ``dataset.zarr.zip`` back with zarr 2 (after registering imagecodecs' numcodecs
codecs, as UMI does) and compares every frame's pose, width and image with the episode.
"""

from __future__ import annotations

import copy
import json
import re
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

zarr = pytest.importorskip("zarr", reason="the export extra (zarr 2) is not installed")
imagecodecs_numcodecs = pytest.importorskip(
    "imagecodecs.numcodecs", reason="the export extra (imagecodecs) is not installed"
)

from export.umi_zarr import (  # noqa: E402
    JPEGXL_CONFIG,
    export_umi_zarr,
    plan_demos,
    umi_zarr_command,
    valid_runs,
)
from schemas.episode_read import iter_camera_frames, read_episode  # noqa: E402
from schemas.labels import LabelsDocument, save_labels  # noqa: E402

# The keys UMI's own numcodecs wrapper (diffusion_policy/codecs/imagecodecs_numcodecs.py) accepts:
# UMI rebuilds the compressor with JpegXl(**config), so .zarray must hold no other key.
UMI_JPEGXL_KEYS = {
    "id", "level", "effort", "distance", "lossless", "decodingspeed", "photometric", "planar",
    "usecontainer", "index", "keeporientation", "numthreads",
}  # fmt: skip
MIN_PSNR_DB = 35.0


@pytest.fixture(scope="session")
def small_episodes(tmp_path_factory) -> list[Path]:
    """Episode MCAPs of a short simulated bimanual session (read-only), shortest first."""
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    root = tmp_path_factory.mktemp("umi_zarr")
    session = simulate(
        root / "session", SimConfig(seed=5, minutes=0.2, resolution=(320, 240), task_id="A038")
    ).session_dir
    ingest_many([session], root / "episodes", IngestOptions())
    episodes = sorted((root / "episodes").glob("*.mcap"), key=lambda p: read_episode(p).n_frames)
    assert len(episodes) >= 2, "the fixture session should give at least two episodes"
    return episodes


def open_buffer(path: Path):
    imagecodecs_numcodecs.register_codecs(verbose=False)
    store = zarr.ZipStore(str(path), mode="r")
    return store, zarr.open_group(store, mode="r")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def reference_224(rgb: np.ndarray) -> np.ndarray:
    """The test's own 224x224 of a decoded frame: centred square of full height, INTER_AREA."""
    h, w = rgb.shape[:2]
    x = (w - h) // 2
    return cv2.resize(rgb[:, x : x + h], (224, 224), interpolation=cv2.INTER_AREA)


def runner_app() -> typer.Typer:
    app = typer.Typer(add_completion=False)
    app.command("umi-zarr")(umi_zarr_command)

    @app.callback()
    def _main() -> None:
        """Local app: umi-zarr as a subcommand, as `umi export umi-zarr`."""

    return app


RUNNER = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})


def check_frames(root, sources: list[tuple[Path, int, int, int, int]]) -> None:
    """Every replay-buffer frame against the episode: (episode, frame_start, frame_end,
    first valid frame of the demonstration, last valid frame) per replay-buffer episode."""
    data = root["data"]
    offset = 0
    for path, a, b, first, last in sources:
        ep = read_episode(path)
        for i, side in enumerate(["right", "left"]):
            T = ep.arms[side].T_world_tcp
            pos = data[f"robot{i}_eef_pos"][offset : offset + b - a]
            rot = data[f"robot{i}_eef_rot_axis_angle"][offset : offset + b - a]
            width = data[f"robot{i}_gripper_width"][offset : offset + b - a]
            np.testing.assert_allclose(pos, T[a:b, :3, 3], atol=1e-6)
            R = Rotation.from_rotvec(rot.astype(np.float64)).as_matrix()
            np.testing.assert_allclose(R, T[a:b, :3, :3], atol=1e-5)
            np.testing.assert_allclose(width[:, 0], ep.arms[side].width_m[a:b], atol=1e-7)
            for name, k in (("start", first), ("end", last)):
                got = data[f"robot{i}_demo_{name}_pose"][offset : offset + b - a]
                assert got.shape == (b - a, 6) and (got == got[0]).all()
                np.testing.assert_allclose(got[0, :3], T[k, :3, 3], atol=1e-9)
                R0 = Rotation.from_rotvec(got[0, 3:]).as_matrix()
                np.testing.assert_allclose(R0, T[k, :3, :3], atol=1e-9)
        for j, side in enumerate(["right", "left"]):
            images = data[f"camera{j}_rgb"]
            n = 0
            for k, rgb in iter_camera_frames(path, side, ep.t_ns, frames=range(a, b)):
                got = images[offset + k - a]
                assert psnr(got, reference_224(rgb)) > MIN_PSNR_DB, (path.name, side, k)
                n += 1
            assert n == b - a
        offset += b - a
    assert offset == data["robot0_eef_pos"].shape[0]


def test_replay_buffer_reads_back_every_frame(small_episodes, tmp_path):
    paths = small_episodes[:2]
    out = tmp_path / "dataset.zarr.zip"
    account = export_umi_zarr(paths, out, jobs=2)
    eps = [read_episode(p) for p in paths]
    assert all(a.valid.all() for ep in eps for a in ep.arms.values()), "fixture: all frames valid"
    lengths = [ep.n_frames for ep in eps]
    assert account.episode_ends == np.cumsum(lengths).tolist()
    assert account.robots == ["right", "left"] and account.cameras == ["right", "left"]
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file left behind"

    store, root = open_buffer(out)
    try:
        n = sum(lengths)
        assert root["meta/episode_ends"].dtype == np.int64
        assert root["meta/episode_ends"][:].tolist() == np.cumsum(lengths).tolist()
        data = root["data"]
        expected = {}
        for i in range(2):
            expected |= {
                f"robot{i}_eef_pos": ((n, 3), np.float32),
                f"robot{i}_eef_rot_axis_angle": ((n, 3), np.float32),
                f"robot{i}_gripper_width": ((n, 1), np.float32),
                f"robot{i}_demo_start_pose": ((n, 6), np.float64),
                f"robot{i}_demo_end_pose": ((n, 6), np.float64),
                f"camera{i}_rgb": ((n, 224, 224, 3), np.uint8),
            }
        assert set(data.array_keys()) == set(expected)
        for name, (shape, dtype) in expected.items():
            assert data[name].shape == shape and data[name].dtype == dtype, name
            if name.endswith("_rgb"):
                assert data[name].chunks == (1, 224, 224, 3)
            else:
                assert data[name].compressor is None, name
        # The stored codec config: UMI's keys only, lossy level 99 on one thread.
        zarray = json.loads(zipfile.ZipFile(out).read("data/camera0_rgb/.zarray"))
        assert zarray["zarr_format"] == 2
        assert set(zarray["compressor"]) == UMI_JPEGXL_KEYS
        assert zarray["compressor"] == JPEGXL_CONFIG
        assert zarray["compressor"]["lossless"] is False
        # One zip member per frame chunk, none written twice.
        names = zipfile.ZipFile(out).namelist()
        assert len(names) == len(set(names))
        assert sum(1 for m in names if re.fullmatch(r"data/camera1_rgb/\d+\.0\.0\.0", m)) == n
        check_frames(
            root,
            [(p, 0, ep.n_frames, 0, ep.n_frames - 1) for p, ep in zip(paths, eps, strict=True)],
        )
    finally:
        store.close()


def labels_doc(ep, clips: list[tuple[int, int]]) -> dict:
    return {
        "schema_version": "1.0",
        "episode_id": ep.episode_id,
        "frame_count": ep.n_frames,
        "source": {"session_id": ep.session_id, "episode_file": str(ep.path.resolve())},
        "clips": [
            {
                "clip_id": f"c{i}",
                "frame_start": a,
                "frame_end": b,
                "task_id": "A038",
                "instruction": "Wipe the table with the sponge.",
            }
            for i, (a, b) in enumerate(clips)
        ],
        "steps": [],
    }


def test_cli_labelled_clips_are_demonstrations(small_episodes, tmp_path):
    path = small_episodes[1]
    ep = read_episode(path)
    n = ep.n_frames
    assert n >= 70, "fixture: the second shortest episode has at least 70 frames"
    clips = [(2, 2 + 30), (n - 30, n)]  # two clips of 30 frames; the rest is unlabelled
    labels = tmp_path / "labels"
    labels.mkdir()
    save_labels(
        labels / f"{ep.episode_id}.labels.json", LabelsDocument.from_json(labels_doc(ep, clips))
    )
    out = tmp_path / "clips.zarr.zip"
    r = RUNNER.invoke(
        runner_app(),
        ["umi-zarr", str(path), "-o", str(out), "--labels-dir", str(labels), "--json", "-j", "2"],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["episode_ends"] == [30, 60]
    assert doc["robots"] == {"robot0": "right", "robot1": "left"}
    assert [(s["clip_id"], s["frame_start"], s["frame_end"]) for s in doc["sources"]] == [
        ("c0", 2, 32),
        ("c1", n - 30, n),
    ]
    assert doc["dropped"] == {ep.episode_id: {"outside every labelled clip": n - 60}}
    assert "wrote" in r.stderr and str(out) in r.stderr
    store, root = open_buffer(out)
    try:
        assert root["meta/episode_ends"][:].tolist() == [30, 60]
        check_frames(root, [(path, a, b, a, b - 1) for a, b in clips])
    finally:
        store.close()


def test_invalid_frames_cut_demonstrations(small_episodes):
    """Frames whose pose or width is not valid never reach the buffer; the demonstration's start
    and end pose are its first and last valid frame's, as in UMI's dataset plan."""
    ep = copy.deepcopy(read_episode(small_episodes[-1]))
    n = ep.n_frames
    assert n >= 80, "fixture: the longest episode has at least 80 frames"
    ep.arms["right"].pose_valid[[0, 1, 40, n - 1]] = False  # cut at 40; first/last not valid
    ep.arms["left"].width_valid[60:70] = False  # and 60..69: [41, 60) is 19 frames, too short
    demos, dropped = plan_demos(ep, None, min_frames=24)
    assert [(d.frame_start, d.frame_end) for d in demos] == [(2, 40), (70, n - 1)]
    assert dropped == {"pose or width not valid": 14, "valid run shorter than 24 frames": 19}
    T = ep.arms["right"].T_world_tcp
    for d in demos:
        np.testing.assert_allclose(d.start_pose["right"][:3], T[2, :3, 3])
        np.testing.assert_allclose(d.end_pose["right"][:3], T[n - 2, :3, 3])
    assert valid_runs(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]
    assert valid_runs(np.zeros(3, bool)) == []


def test_bad_inputs_are_clear_errors_and_write_nothing(small_episodes, tmp_path):
    app = runner_app()
    out = tmp_path / "dataset.zarr.zip"
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("these are notes, not an MCAP file\n")
    r = RUNNER.invoke(app, ["umi-zarr", str(small_episodes[0]), str(not_mcap), "-o", str(out)])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "notes.mcap" in lines[0] and "Traceback" not in r.output
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(small_episodes[0].read_bytes()[:4000])
    r = RUNNER.invoke(app, ["umi-zarr", str(truncated), "-o", str(out)])
    assert r.exit_code == 2 and "truncated.mcap" in r.stderr and "Traceback" not in r.output
    r = RUNNER.invoke(app, ["umi-zarr", str(tmp_path / "missing.mcap"), "-o", str(out)])
    assert r.exit_code == 2 and "missing.mcap" in r.stderr
    assert not out.exists() and not list(tmp_path.glob(".*.tmp")), "nothing half-written"

    out.write_bytes(b"an earlier export")
    r = RUNNER.invoke(app, ["umi-zarr", str(small_episodes[0]), "-o", str(out)])
    assert r.exit_code == 2 and "already exists" in r.stderr and str(out) in r.stderr
    assert out.read_bytes() == b"an earlier export"

    r = RUNNER.invoke(
        app, ["umi-zarr", str(small_episodes[0]), "-o", str(tmp_path / "x.zarr.zip"),
              "--labels-dir", str(tmp_path / "nowhere")],
    )  # fmt: skip
    assert r.exit_code == 2 and "--labels-dir" in r.stderr
    r = RUNNER.invoke(app, ["umi-zarr", "--help"])
    assert r.exit_code == 0 and "robot0 = right" in r.stdout and "--min-frames" in r.stdout
