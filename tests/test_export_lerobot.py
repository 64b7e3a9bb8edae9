"""umi export lerobot: real episodes in (simulator + ingest), a LeRobot v3.0 dataset out, read back
with pyarrow and PyAV and compared frame by frame with the episodes."""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from export.frames import ExportInputError, VideoPacket, needed_for_decoding
from export.lerobot import LeRobotOptions, export_lerobot, state_names
from export.stats import downsample, sample_indices
from schemas.episode_read import iter_camera_frames, read_episode
from schemas.errors import UserError
from schemas.labels import LabelsDocument, render_sentence, save_labels
from schemas.versioning import LABELS
from umi.cli import app

FPS = 30
runner = CliRunner(env={"COLUMNS": "200", "NO_COLOR": "1", "TERM": "dumb"})
_CACHE: dict[str, object] = {}


def step_sentence(eid: str) -> str:
    return render_sentence("lift", f"cup {eid[-1]}", "right")


def clip_instruction(eid: str) -> str:
    return f"Wipe the table, episode {eid[-1]}."


def write_labels(episodes: Path, labels_dir: Path) -> None:
    """A clip over every frame and a step over its first half, per episode."""
    labels_dir.mkdir(parents=True, exist_ok=True)
    for path in sorted(episodes.glob("*.mcap")):
        ep = read_episode(path)
        n = ep.n_frames
        doc = {
            "schema_version": LABELS,
            "episode_id": ep.episode_id,
            "frame_count": n,
            "source": {"session_id": ep.session_id, "episode_file": path.name},
            "clips": [
                {
                    "clip_id": "c0",
                    "frame_start": 0,
                    "frame_end": n,
                    "task_id": "A038",
                    "instruction": clip_instruction(ep.episode_id),
                }
            ],
            "steps": [
                {
                    "step_id": "s0",
                    "clip_id": "c0",
                    "frame_start": 0,
                    "frame_end": n // 2,
                    "hand": "right",
                    "object": f"cup {ep.episode_id[-1]}",
                    "primitive": "lift",
                    "sentence": step_sentence(ep.episode_id),
                    "variants": {"rewrites": [], "simplified": []},
                    "provenance": {"labeler": "human", "edited_fields": []},
                }
            ],
        }
        save_labels(labels_dir / f"{ep.episode_id}.labels.json", LabelsDocument.from_json(doc))


@pytest.fixture(scope="session")
def small_episodes(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(h264 episodes, jpeg episodes, labels): 0.3 simulated minutes at 320x240, ingested twice."""
    if "eps" not in _CACHE:
        from umi_ingest.run import ingest_many
        from umi_ingest.session import IngestOptions
        from umi_sim.session import SimConfig, simulate

        root = tmp_path_factory.mktemp("export_sim")
        config = SimConfig(seed=13, minutes=0.3, task_id="A038", resolution=(320, 240))
        session = simulate(root / "session", config).session_dir
        ingest_many([session], root / "h264", IngestOptions())
        ingest_many([session], root / "jpeg", IngestOptions(image_codec="jpeg"))
        write_labels(root / "h264", root / "labels")
        _CACHE["eps"] = (root / "h264", root / "jpeg", root / "labels")
    return _CACHE["eps"]  # type: ignore[return-value]


@pytest.fixture(scope="session")
def exported(small_episodes, tmp_path_factory) -> tuple[Path, object]:
    if "out" not in _CACHE:
        h264, _, labels = small_episodes
        out = tmp_path_factory.mktemp("lerobot") / "ds"
        _CACHE["out"] = (out, export_lerobot([h264], out, LeRobotOptions(labels_dir=labels)))
    return _CACHE["out"]  # type: ignore[return-value]


def episode_rows(root: Path) -> list[dict]:
    return pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()


def data_rows(root: Path) -> list[dict]:
    files = sorted((root / "data").rglob("*.parquet"))
    return [r for f in files for r in pq.read_table(f).to_pylist()]


def decode_file(path: Path) -> dict[int, np.ndarray]:
    """slot -> RGB image of every frame in an MP4 (slot = pts / (1/fps))."""
    out = {}
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        for f in c.decode(s):
            slot = f.pts * s.time_base * FPS
            assert slot.denominator == 1, f"{path}: pts {f.pts} off the 1/fps grid"
            out[int(slot)] = f.to_ndarray(format="rgb24")
    assert sorted(out) == list(range(len(out))), f"{path}: slots are not 0..n-1"
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def check_videos(root: Path, episodes: Path, min_psnr: float) -> dict[str, int]:
    """Every frame of every camera against the episode; returns passthrough / encoded counts."""
    info = json.loads((root / "meta/info.json").read_text())
    counts = {"passthrough": 0, "encoded": 0}
    cache: dict[Path, dict[int, np.ndarray]] = {}
    for row in episode_rows(root):
        path = episodes / f"{row['umi/episode_id']}.mcap"
        ep = read_episode(path)
        for side in ep.cameras:
            key = f"observation.images.{side}"
            mp4 = root / info["video_path"].format(
                video_key=key,
                chunk_index=row[f"videos/{key}/chunk_index"],
                file_index=row[f"videos/{key}/file_index"],
            )
            frames = cache.setdefault(mp4, decode_file(mp4))
            first = Fraction(row[f"videos/{key}/from_timestamp"]).limit_denominator(10_000) * FPS
            assert first.denominator == 1
            to = row[f"videos/{key}/to_timestamp"]
            assert to == pytest.approx(row[f"videos/{key}/from_timestamp"] + ep.n_frames / FPS)
            passthrough = row[f"umi/{key}/passthrough"]
            counts["passthrough" if passthrough else "encoded"] += 1
            for k, rgb in iter_camera_frames(path, side, ep.t_ns):
                got = frames[int(first) + k]
                if passthrough:
                    assert np.array_equal(got, rgb), f"{path} {side} frame {k}"
                else:
                    assert psnr(got, rgb) >= min_psnr, f"{path} {side} frame {k}"
    return counts


def test_info_json_is_lerobot_v3(exported, small_episodes):
    root, summary = exported
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    for key in (
        "total_episodes", "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb",
        "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits", "features",
    ):  # fmt: skip
        assert key in info, key
    eps = [read_episode(p) for p in sorted(small_episodes[0].glob("*.mcap"))]
    assert info["total_episodes"] == len(eps) == summary.episodes
    assert info["total_frames"] == sum(e.n_frames for e in eps)
    assert info["splits"] == {"train": f"0:{len(eps)}"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    f = info["features"]
    names = state_names(("right", "left"))
    assert f["observation.state"] == {"dtype": "float32", "shape": [16], "names": names}
    assert f["action"] == f["observation.state"]
    assert names[3:7] == ["right_tcp_qx", "right_tcp_qy", "right_tcp_qz", "right_tcp_qw"]
    for side in ("left", "right"):
        v = f[f"observation.images.{side}"]
        assert v["dtype"] == "video" and v["shape"] == [240, 320, 3]
        assert v["names"] == ["height", "width", "channels"]
        assert v["info"] == {
            "video.height": 240, "video.width": 320, "video.codec": "h264",
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
            "video.channels": 3, "has_audio": False,
        }  # fmt: skip
    for name in ("frame_index", "episode_index", "index", "task_index"):
        assert f[name] == {"dtype": "int64", "shape": [1], "names": None}
    assert f["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}


def test_every_frame_matches_its_episode(exported, small_episodes):
    root, _ = exported
    h264, _, labels = small_episodes
    rows = data_rows(root)
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pylist()
    task_text = {t["task_index"]: t["task"] for t in tasks}
    assert sorted(task_text) == list(range(len(tasks)))
    assert [r["index"] for r in rows] == list(range(len(rows)))
    eps = episode_rows(root)
    for e, row in enumerate(eps):
        ep = read_episode(h264 / f"{row['umi/episode_id']}.mcap")
        n = ep.n_frames
        assert row["episode_index"] == e and row["length"] == n
        frames = rows[row["dataset_from_index"] : row["dataset_to_index"]]
        assert len(frames) == n and all(f["episode_index"] == e for f in frames)
        assert [f["frame_index"] for f in frames] == list(range(n))
        ts = np.array([f["timestamp"] for f in frames])
        assert np.array_equal(ts, (np.arange(n) / FPS).astype(np.float32))
        assert [f["exposure_time_ns"] for f in frames] == ep.t_ns.tolist()
        state = np.array([f["observation.state"] for f in frames], dtype=np.float64)
        action = np.array([f["action"] for f in frames], dtype=np.float64)
        for a, arm in enumerate(("right", "left")):
            s = state[:, 8 * a : 8 * a + 8]
            track = ep.arms[arm]
            assert np.allclose(s[:, :3], track.T_world_tcp[:, :3, 3], atol=1e-6)
            R = Rotation.from_quat(s[:, 3:7]).as_matrix()  # scipy: x, y, z, w
            assert np.allclose(R, track.T_world_tcp[:, :3, :3], atol=1e-5)
            assert np.all(np.sum(s[1:, 3:7] * s[:-1, 3:7], axis=1) >= 0)  # no sign flips
            assert np.allclose(s[:, 7], track.width_m, atol=1e-7)
        assert np.array_equal(action[:-1], state[1:]) and np.array_equal(action[-1], state[-1])
        texts = [task_text[f["task_index"]] for f in frames]
        eid = ep.episode_id
        assert texts == [step_sentence(eid)] * (n // 2) + [clip_instruction(eid)] * (n - n // 2)
        assert row["tasks"] == [step_sentence(eid), clip_instruction(eid)]


def test_video_frames_exact_when_passed_through_and_close_when_encoded(exported, small_episodes):
    root, summary = exported
    counts = check_videos(root, small_episodes[0], min_psnr=35.0)
    # The fixture has both: episodes passed through (some with a lead-in from the keyframe
    # before them) and episodes that must be encoded (decode-only messages between frames).
    assert counts["passthrough"] >= 2 and counts["encoded"] >= 1, counts
    reasons = summary.video["observation.images.right"]["reasons"]
    assert set(reasons) == {"decode-only video messages between episode frames"}


def test_stats_cover_every_feature_in_lerobot_layout(exported):
    root, _ = exported
    stats = json.loads((root / "meta/stats.json").read_text())
    keys = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    info = json.loads((root / "meta/info.json").read_text())
    assert set(stats) == set(info["features"])
    rows = data_rows(root)
    state = np.array([r["observation.state"] for r in rows], dtype=np.float32).astype(np.float64)
    s = stats["observation.state"]
    assert set(s) == keys and s["count"] == [len(rows)]
    assert np.allclose(s["mean"], state.mean(axis=0)) and np.allclose(s["min"], state.min(axis=0))
    assert np.allclose(s["q50"], np.quantile(state, 0.5, axis=0))
    for side in ("left", "right"):
        img = stats[f"observation.images.{side}"]
        assert set(img) == keys
        assert np.array(img["mean"]).shape == (3, 1, 1)
        assert 0 <= np.min(img["min"]) <= np.max(img["max"]) <= 1
    ep = episode_rows(root)[0]
    assert np.array(ep["stats/observation.images.left/q99"]).shape == (3, 1, 1)
    assert ep["stats/observation.state/count"] == [ep["length"]]
    assert ep["stats/observation.images.left/count"] == [ep["length"]]  # all frames up to 100
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]


def test_image_stats_are_lerobots_sample_of_the_episode(exported, small_episodes):
    """Each episode's image statistics, recomputed here the way LeRobot's compute_stats does:
    its sample of frames (all up to 100), each whole frame to RGB, strided, per channel."""
    root, summary = exported
    for row in episode_rows(root)[:2]:
        path = small_episodes[0] / f"{row['umi/episode_id']}.mcap"
        ep = read_episode(path)
        want = sample_indices(ep.n_frames)
        imgs = [downsample(rgb) for _, rgb in iter_camera_frames(path, "left", ep.t_ns, want)]
        x = np.stack(imgs).reshape(-1, 3).astype(np.float64) / 255.0
        key = "stats/observation.images.left"
        assert row[f"{key}/count"] == [len(want)]
        assert np.allclose(np.ravel(row[f"{key}/mean"]), x.mean(axis=0), atol=1e-9)
        assert np.allclose(np.ravel(row[f"{key}/std"]), x.std(axis=0), atol=1e-9)
        assert np.allclose(np.ravel(row[f"{key}/q50"]), np.quantile(x, 0.5, axis=0))
        assert np.allclose(np.ravel(row[f"{key}/max"]), x.max(axis=0))
    # every video message was decoded to a frame or skipped as not needed by the sample (none
    # lost); a copied short episode's sample is all its frames, so only lead-in/tail is skipped
    messages = sum(
        len(m)
        for p in small_episodes[0].glob("*.mcap")
        for m in read_episode(p, video=True).video.values()
    )
    assert summary.frames_decoded + summary.packets_not_decoded == messages


def test_decoding_stops_after_a_keyframe_intervals_last_wanted_frame():
    # frames 0..9, IDR at 0 and 5, a lead-in decode-only message before frame 0
    kinds = [(None, True)] + [(k, k in (5,)) for k in range(10)]
    packets = [VideoPacket(k, b"", kf) for k, kf in kinds]
    need = needed_for_decoding(packets, {0, 2, 7})
    # lead-in + 0..2 (interval 1 up to its last wanted frame), 5..7 (from the IDR at 5)
    assert need == [True, True, True, True, False, False, True, True, True, False, False]
    assert all(needed_for_decoding(packets, set(range(10))))


def test_files_split_at_the_size_limits(small_episodes, tmp_path):
    h264, _, labels = small_episodes
    out = tmp_path / "ds"
    opts = LeRobotOptions(labels_dir=labels, data_files_size_in_mb=0.01, video_files_size_in_mb=0.5)
    summary = export_lerobot([h264], out, opts)
    assert summary.files["data"] >= 3 and summary.files["observation.images.left"] >= 2
    assert len(list((out / "data/chunk-000").glob("file-*.parquet"))) == summary.files["data"]
    rows = episode_rows(out)
    assert len({r["data/file_index"] for r in rows}) == summary.files["data"]
    for r in rows:  # each episode lies whole in the file its row names
        t = pq.read_table(out / f"data/chunk-000/file-{r['data/file_index']:03d}.parquet")
        idx = t.column("index").to_pylist()
        assert r["dataset_from_index"] in idx and r["dataset_to_index"] - 1 in idx
    info = json.loads((out / "meta/info.json").read_text())
    assert info["data_files_size_in_mb"] == 0.01 and info["video_files_size_in_mb"] == 0.5
    check_videos(out, h264, min_psnr=35.0)


def test_jpeg_episodes_are_encoded(small_episodes, tmp_path):
    _, jpeg, labels = small_episodes
    out = tmp_path / "ds"
    summary = export_lerobot([jpeg], out, LeRobotOptions(labels_dir=labels))
    for v in summary.video.values():
        assert v["passthrough"] == 0 and v["reasons"] == {
            "JPEG images in the episode": v["encoded"]
        }
    # RGB JPEG content loses chroma detail in yuv420p, on top of the encoder's CRF 18.
    counts = check_videos(out, jpeg, min_psnr=32.0)
    assert counts["passthrough"] == 0


def test_av1_reencodes_with_svtav1(small_episodes, tmp_path):
    h264, _, labels = small_episodes
    one = sorted(h264.glob("*.mcap"))[0]
    out = tmp_path / "ds"
    summary = export_lerobot([one], out, LeRobotOptions(labels_dir=labels, video_codec="av1"))
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.images.left"]["info"]["video.codec"] == "av1"
    assert summary.video["observation.images.left"]["reasons"] == {"--video-codec av1": 1}
    check_videos(out, h264, min_psnr=30.0)


def test_where_filters_with_the_catalog_language(small_episodes, tmp_path):
    h264, _, labels = small_episodes
    lengths = {p.stem: read_episode(p).n_frames for p in h264.glob("*.mcap")}
    out = tmp_path / "ds"
    summary = export_lerobot([h264], out, LeRobotOptions(labels_dir=labels, where="frames>=100"))
    kept = sorted(e for e, n in lengths.items() if n >= 100)
    assert [r["umi/episode_id"] for r in episode_rows(out)] == kept
    assert set(summary.filtered) == set(lengths) - set(kept)
    with pytest.raises(UserError, match="--where"):
        export_lerobot([h264], tmp_path / "x", LeRobotOptions(labels_dir=labels, where="frames>>1"))
    assert not (tmp_path / "x").exists()


def no_output(parent: Path, name: str) -> bool:
    return not (parent / name).exists() and not list(parent.glob(f".{name}.*"))


def test_episode_without_labels_is_refused_or_takes_the_brief(small_episodes, tmp_path):
    h264, _, _ = small_episodes
    empty = tmp_path / "no_labels"
    empty.mkdir()
    with pytest.raises(ExportInputError, match="no labels sidecar.*--unlabelled brief"):
        export_lerobot([h264], tmp_path / "ds", LeRobotOptions(labels_dir=empty))
    assert no_output(tmp_path, "ds")
    one = sorted(h264.glob("*.mcap"))[0]
    summary = export_lerobot(
        [one], tmp_path / "ds", LeRobotOptions(labels_dir=empty, require_labels=False)
    )
    brief = read_episode(one).task_brief
    assert brief and summary.unlabelled == [one.stem]
    tasks = pq.read_table(tmp_path / "ds/meta/tasks.parquet").to_pylist()
    assert tasks == [{"task_index": 0, "task": brief}]


def test_unreadable_mcap_names_the_file_and_writes_nothing(small_episodes, tmp_path):
    h264, _, labels = small_episodes
    src = tmp_path / "eps"
    shutil.copytree(h264, src)
    bad = sorted(src.glob("*.mcap"))[1]
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])  # truncated: no footer
    with pytest.raises(ExportInputError, match=bad.name):
        export_lerobot([src], tmp_path / "ds", LeRobotOptions(labels_dir=labels))
    assert no_output(tmp_path, "ds")


def test_a_failure_while_writing_leaves_no_half_dataset(small_episodes, tmp_path):
    h264, _, labels = small_episodes
    bad_labels = tmp_path / "labels"
    shutil.copytree(labels, bad_labels)
    last = sorted(bad_labels.glob("*.labels.json"))[-1]
    doc = json.loads(last.read_text())
    doc["frame_count"] += 1  # found only when that episode is read, after others were written
    last.write_text(json.dumps(doc))
    with pytest.raises(ExportInputError, match="frame_count"):
        export_lerobot([h264], tmp_path / "ds", LeRobotOptions(labels_dir=bad_labels))
    assert no_output(tmp_path, "ds")


def test_cli_exports_and_refuses_a_full_output_folder(small_episodes, tmp_path):
    h264, _, labels = small_episodes
    one = sorted(h264.glob("*.mcap"))[0]
    out = tmp_path / "ds"
    args = ["export", "lerobot", str(one), "-o", str(out), "--labels-dir", str(labels)]
    ok = runner.invoke(app, [*args, "--json"])
    assert ok.exit_code == 0, ok.output
    summary = json.loads(ok.stdout[ok.stdout.index("{") :])
    assert summary["episodes"] == 1 and (out / "meta/info.json").exists()
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "not an empty folder" in again.output
    usage = runner.invoke(app, ["export", "lerobot", "--help"])
    assert usage.exit_code == 0 and "quaternion x, y, z, w" in usage.output
