"""``--executor ray`` on a real local Ray (2 CPUs, started once for this module, on loopback):
the same bytes as the local executor for ingest, qc detect and shard; a worker killed mid-task
is retried; a damaged input becomes its failure record; the window bounds what is in flight."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import executor_tasks as tasks
import psutil
import pytest
from typer.testing import CliRunner

from curate.detect import detect
from schemas import catalog
from schemas.episode_read import read_episode
from schemas.errors import MissingExtra
from schemas.executor import Executor, ExecutorOptions, TaskFailed
from schemas.labels import LabelsDocument, render_sentence, save_labels
from schemas.versioning import LABELS
from shard.run import GROUP_FRAMES, ShardOptions, episode_groups, run_shard
from umi.cli import app
from umi_ingest.run import ingest_many
from umi_ingest.session import IngestOptions
from umi_sim.session import SimConfig, simulate

RAY_CPUS = 2
LOCAL = ExecutorOptions()  # in this process, one at a time: the reference
RAY = ExecutorOptions(kind="ray", jobs=RAY_CPUS)


@pytest.fixture(scope="module")
def ray_cluster():
    # Before ray is imported: its services then bind to loopback (what schemas.executor does).
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    ray.init(address="local", num_cpus=RAY_CPUS, include_dashboard=False)
    # The tests' own task functions travel by value: Ray's workers cannot import tests/.
    ray.cloudpickle.register_pickle_by_value(tasks)
    assert ray.util.get_node_ip_address() == "127.0.0.1"
    yield ray
    ray.shutdown()


def _files(root: Path) -> dict[str, str]:
    """Every file under ``root`` (relative path -> sha256)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> list[Path]:
    """Two small simulated sessions and, between them, one whose videos are not videos."""
    root = tmp_path_factory.mktemp("ray_sessions")
    good = [
        simulate(root / f"s{i}", SimConfig(seed=30 + i, minutes=0.1, resolution=(160, 120)))
        for i in range(2)
    ]
    damaged = root / "s0-damaged"
    shutil.copytree(good[0].session_dir, damaged)
    doc = json.loads((damaged / "session.json").read_text())
    doc["session_id"] = "damaged-session"
    (damaged / "session.json").write_text(json.dumps(doc))
    for video in damaged.glob("*.mp4"):
        video.write_bytes(b"not a video")
    return [good[0].session_dir, damaged, good[1].session_dir]


@pytest.fixture(scope="module")
def local_ingest(sessions, tmp_path_factory):
    out = tmp_path_factory.mktemp("ingest_local") / "out"
    return out, ingest_many(sessions, out, IngestOptions(), executor=LOCAL)


@pytest.fixture(scope="module")
def ray_ingest(sessions, ray_cluster, tmp_path_factory):
    out = tmp_path_factory.mktemp("ingest_ray") / "out"
    shown = []
    outcomes = ingest_many(
        sessions, out, IngestOptions(), executor=RAY, progress=lambda *a: shown.append(a)
    )
    return out, outcomes, shown


def test_ray_ingest_writes_the_local_executors_bytes(local_ingest, ray_ingest):
    (local_out, local_outcomes), (ray_out, ray_outcomes, shown) = local_ingest, ray_ingest
    assert sorted(o.status for o in ray_outcomes) == ["ingested", "ingested", "quarantined"]
    accounts = [
        sorted((o.session_id, o.status, o.reason, o.frames_written) for o in outcomes)
        for outcomes in (local_outcomes, ray_outcomes)
    ]
    assert accounts[0] == accounts[1]
    files = _files(ray_out)
    assert any(name.endswith(".mcap") for name in files)
    assert catalog.EPISODES_FILE in files and catalog.SESSIONS_FILE in files
    assert files == _files(local_out)
    # The tasks' own progress reached the driver (per camera and per episode), as locally.
    assert {a[1] for a in shown} >= {"episodes", "right camera"}


def test_a_damaged_session_on_ray_is_quarantined_and_the_others_go_on(ray_ingest, sessions):
    out, outcomes, _ = ray_ingest
    by_id = {o.session_id: o for o in outcomes}
    bad = by_id["damaged-session"]
    assert bad.status == "quarantined" and "mp4" in bad.reason
    record = json.loads((out / "quarantine" / "damaged-session.json").read_text())
    assert record["reason"] == bad.reason and record["source"] == str(sessions[1])
    assert [o.status for o in outcomes if o.session_id != "damaged-session"] == ["ingested"] * 2


class _Killer(threading.Thread):
    """Kills (SIGKILL) the first process whose title says it runs Ray task ``name``."""

    def __init__(self, name: str):
        super().__init__(daemon=True)
        self.title = f"ray::{name}"
        self.killed: int | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set() and self.killed is None:
            for p in psutil.process_iter(["cmdline"]):
                cmdline = p.info["cmdline"] or []
                if cmdline and cmdline[0].strip() == self.title:
                    os.kill(p.pid, signal.SIGKILL)
                    self.killed = p.pid
                    return
            time.sleep(0.02)


def test_a_worker_killed_mid_session_is_retried_and_the_output_is_the_same(
    sessions, local_ingest, ray_cluster, tmp_path
):
    killer = _Killer("ingest_task")
    killer.start()
    try:
        outcomes = ingest_many(sessions, tmp_path / "out", IngestOptions(), executor=RAY)
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed is not None and not psutil.pid_exists(killer.killed)
    assert sorted(o.status for o in outcomes) == ["ingested", "ingested", "quarantined"]
    assert _files(tmp_path / "out") == _files(local_ingest[0])


class _MarkerKiller(_Killer):
    """Kills the process whose pid a task wrote into ``marker``."""

    def __init__(self, marker: Path):
        super().__init__("")
        self.marker = marker

    def run(self) -> None:
        while not self.stop.is_set() and self.killed is None:
            if self.marker.exists():
                self.killed = int(self.marker.read_text())
                os.kill(self.killed, signal.SIGKILL)
                return
            time.sleep(0.02)


def test_a_ray_worker_killed_more_often_than_retried_is_a_failure_record(ray_cluster, tmp_path):
    markers = [tmp_path / "quick0", tmp_path / "slow", tmp_path / "quick1"]
    killer = _MarkerKiller(markers[1])
    killer.start()
    try:
        with Executor(ExecutorOptions(kind="ray", jobs=2, max_retries=0)) as pool:
            results = dict(pool.map(tasks.sleep_until_killed, markers))
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed is not None
    failed = results[markers[1]]
    assert isinstance(failed, TaskFailed) and failed.lost and "died" in failed.reason
    quick = [results[markers[0]], results[markers[2]]]
    assert all(isinstance(r, int) and r not in (os.getpid(), killer.killed) for r in quick)


def test_the_local_pool_runs_again_the_tasks_of_a_pool_a_killed_worker_broke(tmp_path):
    markers = [tmp_path / "slow", tmp_path / "quick0", tmp_path / "quick1"]
    killer = _MarkerKiller(markers[0])
    killer.start()
    try:
        with Executor(ExecutorOptions(jobs=2, max_retries=1)) as pool:
            results = dict(pool.map(tasks.sleep_until_killed, markers))
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed is not None
    assert all(isinstance(r, int) and r not in (-1, killer.killed) for r in results.values())


@pytest.mark.parametrize("ordered", [True, False])
def test_no_more_than_the_window_is_in_flight(ordered, ray_cluster):
    window, n = 3, 12
    pulled = 0

    def items():
        nonlocal pulled
        for i in range(n):
            pulled += 1
            yield i

    out_of_driver = []
    shown = []
    options = ExecutorOptions(kind="ray", jobs=RAY_CPUS, window=window)
    with Executor(options, progress=lambda *a: shown.append(a)) as pool:
        for received, (item, result) in enumerate(
            pool.map(tasks.double, items(), ordered=ordered), 1
        ):
            # Taken from the iterable but not yet handed back: at most the window.
            out_of_driver.append(pulled - (received - 1))
            assert pulled - received < window
            if item == 5:
                assert isinstance(result, TaskFailed) and not result.lost
                assert isinstance(result.error, ValueError)
            else:
                assert result == 2 * item
    assert pulled == n and max(out_of_driver) == window
    assert sorted(a[1] for a in shown) == list(range(n))


def test_ray_qc_detect_writes_the_local_executors_bytes(local_ingest, ray_cluster, tmp_path):
    copies = {}
    for name in ("local", "ray"):
        copies[name] = tmp_path / name
        shutil.copytree(local_ingest[0], copies[name])
        (copies[name] / "zz_truncated_ep0000.mcap").write_bytes(b"\x89MCAP0\r\n")  # unreadable
    reports = {
        "local": detect([copies["local"]], executor=LOCAL),
        "ray": detect([copies["ray"]], executor=RAY),
    }
    assert reports["ray"].checked == reports["local"].checked and len(reports["ray"].checked) > 2
    assert [Path(p).name for p in reports["ray"].failed] == ["zz_truncated_ep0000.mcap"]
    # The same reason, naming each copy's own file.
    reasons = {
        name: [why.replace(str(copies[name]), "COPY") for why in reports[name].failed.values()]
        for name in reports
    }
    assert reasons["ray"] == reasons["local"] and "COPY/zz_truncated" in reasons["ray"][0]
    assert (copies["ray"] / catalog.QC_FLAGS_FILE).exists()
    assert _files(copies["ray"]) == _files(copies["local"])


def _one_step(episode_path: Path) -> LabelsDocument:
    """Labels for a session too short for the simulator's steps: one step over the episode."""
    ep = read_episode(episode_path)
    sentence = render_sentence("reach", "block", "right")
    span = {"frame_start": 0, "frame_end": ep.n_frames}
    step = {"step_id": "s0", "clip_id": "c0", "hand": "right", "object": "block"}
    step |= {"primitive": "reach", "sentence": sentence, **span}
    step |= {"variants": {"rewrites": [], "simplified": []}}
    step |= {"provenance": {"labeler": "human", "edited_fields": []}}
    clip = {"clip_id": "c0", "task_id": "A038", "instruction": sentence, **span}
    doc = {
        "schema_version": LABELS,
        "episode_id": ep.episode_id,
        "frame_count": ep.n_frames,
        "source": {"session_id": ep.session_id, "episode_file": episode_path.name},
        "clips": [clip],
        "steps": [step],
    }
    return LabelsDocument.from_json(doc, "test labels")


def test_ray_shard_writes_the_local_executors_bytes(local_ingest, ray_cluster, tmp_path):
    episodes = local_ingest[0]
    labels = tmp_path / "labels"
    labels.mkdir()
    for ep in sorted(episodes.glob("*.mcap")):
        doc = _one_step(ep)
        save_labels(labels / f"{doc.episode_id}.labels.json", doc)
    opts = ShardOptions(labels_dir=labels, shard_samples=40, val_fraction=0.2, seed=3)
    local = run_shard([episodes], tmp_path / "local", opts)
    ray = run_shard([episodes], tmp_path / "ray", replace(opts, jobs=2, executor="ray"))
    assert local.ok and ray.ok and sum(ray.samples.values()) > 40  # several shards
    # The manifest says when it was written; everything else in it is the same.
    manifests = [json.loads((tmp_path / n / "manifest.json").read_text()) for n in ("local", "ray")]
    for m in manifests:
        m.pop("created_at_utc")
    assert manifests[0] == manifests[1]
    files = {n: _files(tmp_path / n) for n in ("local", "ray")}
    for f in files.values():
        f.pop("manifest.json")
    assert files["ray"] == files["local"] and any(n.endswith(".tar") for n in files["ray"])


def test_without_ray_installed_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets where it is absent
    with pytest.raises(MissingExtra, match=r"umi-pipeline\[ray\]"):
        Executor(ExecutorOptions(kind="ray")).__enter__()


@pytest.mark.parametrize(
    "command", [["ingest", "-o", "{out}"], ["qc", "detect"], ["shard", "-o", "{out}"]]
)
def test_a_ray_address_without_the_ray_executor_is_a_usage_error(command, tmp_path):
    args = [a.format(out=tmp_path / "out") for a in command]
    result = CliRunner().invoke(app, [*args, str(tmp_path), "--ray-address", "auto"])
    assert result.exit_code == 2
    assert "--ray-address needs --executor ray" in result.output


def test_episode_groups_keep_the_order_and_size_tasks_by_frames():
    frames = {"a": 1000, "b": 1000, "c": 2000, "d": None, "e": 10, "f": 10, "g": 10, "h": 4000}
    groups = episode_groups(list(frames), frames.get, workers=1)
    assert [e for g in groups for e in g] == list(frames)
    # At most GROUP_FRAMES a group (one longer episode alone), an unknown length alone, and with
    # 8 episodes for one worker no more than 4 a group (two tasks per worker at least).
    assert groups == [("a", "b"), ("c",), ("d",), ("e", "f", "g"), ("h",)]
    assert GROUP_FRAMES == 3600
    assert episode_groups(list(frames), frames.get, workers=4) == [(e,) for e in frames]
