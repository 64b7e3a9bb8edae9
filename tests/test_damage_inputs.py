"""Damaged input artifacts through every command that reads them: session folders, MP4s, CSV logs,
session.json, episode MCAPs, labels sidecars, and outputs that cannot be written.

Each damage is truncated, zero-byte, bit-flipped or of the wrong type. What must hold: a clear
message naming the file or a failure record with the reason, exit code 1 (a batch with failures)
or 2 (bad input), never a traceback, nothing else lost, and the rest of the batch processed.

Built once per module: one small simulated session (real MP4s), ingested (real MCAPs), labelled;
every command runs once over a batch holding every damaged variant beside a good item.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from schemas import catalog
from schemas.raw_logs import read_tracker_log, write_tracker_log
from umi.cli import app
from umi_ingest.run import ingest_many
from umi_ingest.session import IngestOptions
from umi_sim.session import SimConfig, simulate

runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
KINDS = ("truncated", "zero_byte", "bit_flipped", "wrong_type")
NOT_TEXT = b"\x89PNG\r\n\x1a\n" + bytes(range(256))  # a binary file where text belongs
NOT_BINARY = b'{"this is": "JSON, not the file that belongs here"}\n'


def damage(path: Path, kind: str, text: bool) -> None:
    """Damage ``path`` in place. Bit flips set the high bit of bytes in its middle third (in a
    text file that is never valid UTF-8, so the damage is always there to be found)."""
    data = bytearray(path.read_bytes())
    if kind == "truncated":
        data = data[: len(data) // 2]  # mid-line for a CSV, before the index for an MP4
    elif kind == "zero_byte":
        data = bytearray()
    elif kind == "bit_flipped":
        for i in range(len(data) // 3, 2 * len(data) // 3, max(len(data) // 60, 1)):
            data[i] ^= 0x80 if text else 0xFF
    elif kind == "wrong_type":
        data = bytearray(NOT_TEXT if text else NOT_BINARY)
    path.write_bytes(bytes(data))


def run(*args: str):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.output and r.exit_code != 70, r.output
    assert not isinstance(r.exception, Exception) or isinstance(r.exception, SystemExit), r.output
    return r


# -- the module's inputs, built once ---------------------------------------------------------------


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> tuple[Path, Path, dict]:
    """(session folder, its episodes folder with labelled episodes, its ground truth)."""
    root = tmp_path_factory.mktemp("damage")
    config = SimConfig(seed=12, minutes=0.2, resolution=(320, 240), task_id="F010")
    session = simulate(root / "good", config).session_dir
    truth = json.loads((session / "ground_truth" / "truth.json").read_text())
    offset = truth.get("clock", {}).get("right_camera", {}).get("offset_ms")
    episodes = root / "episodes"
    (outcome,) = ingest_many([session], episodes, IngestOptions(offset_ms=offset))
    assert outcome.status == "ingested" and len(outcome.episodes) >= 2, outcome
    assert run("annotate", "steps", episodes).exit_code == 0
    shutil.rmtree(session / "ground_truth")  # a raw session, as a rig writes it
    return session, episodes, {"offset_ms": offset, "outcome": outcome}


# -- raw session folders: umi validate and umi ingest ---------------------------------------------


def _doc(folder: Path) -> dict:
    return json.loads((folder / "session.json").read_text())


def _gripper_log(folder: Path) -> Path:
    doc = _doc(folder)
    return folder / next(t["pose_log"] for t in doc["trackers"] if t["role"] == "right_gripper")


def _edit_rows(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def _bad_counter(lines: list[str]) -> list[str]:
    c, d, h = lines[100].split(",")
    lines[100] = f"{int(c) - 400},{d},{h}"  # one counter 400 too low; its times are fine
    return lines


def _no_pose_rows(folder: Path) -> Path:
    log = _gripper_log(folder)
    log.write_text(log.read_text().splitlines()[0] + "\n")  # the header, no rows
    return log


def _never_valid(folder: Path) -> Path:
    path = _gripper_log(folder)
    log = read_tracker_log(path)
    n = len(log)
    write_tracker_log(
        path, log.host_time_ns, log.T, np.zeros(n, bool), log.connected, log.tracking_result
    )
    return path


def _file_damage(rel: str, kind: str, text: bool):
    def apply(folder: Path) -> Path:
        damage(folder / rel, kind, text)
        return folder / rel

    return apply


def _gripper_damage(kind: str):
    def apply(folder: Path) -> Path:
        damage(_gripper_log(folder), kind, text=True)
        return _gripper_log(folder)

    return apply


def _rows(rel: str, edit):
    def apply(folder: Path) -> Path:
        _edit_rows(folder / rel, edit)
        return folder / rel

    return apply


def _unlisted(folder: Path) -> Path:
    extra = folder / "trackers" / "LHR-00UNLIST.csv"
    shutil.copy(_gripper_log(folder), extra)
    return extra


# name -> (damage, what ingest does: "quarantined", "ingested" or None when either is right).
# Validate must report every one of them with the damaged file named, except the MP4 bit flip:
# flipped bytes inside H.264 data are found only by decoding, which validate does not do.
TS = "right_camera_timestamps.csv"
SESSION_CASES = {
    **{f"mp4_{k}": (_file_damage("right_camera.mp4", k, False), "quarantined") for k in KINDS},
    "mp4_bit_flipped": (_file_damage("right_camera.mp4", "bit_flipped", False), None),
    "timestamps_truncated": (_file_damage(TS, "truncated", True), "ingested"),
    "timestamps_zero_byte": (_file_damage(TS, "zero_byte", True), "quarantined"),
    "timestamps_bit_flipped": (_file_damage(TS, "bit_flipped", True), None),
    "timestamps_wrong_type": (_file_damage(TS, "wrong_type", True), "quarantined"),
    "timestamps_extra_rows": (_rows(TS, lambda ls: ls + ls[-10:]), "ingested"),
    "timestamps_bad_counter": (_rows(TS, _bad_counter), "ingested"),
    "timestamps_junk_row": (_rows(TS, lambda ls: ls[:100] + ["junk,row,!"] + ls[100:]), "ingested"),
    "tracker_truncated": (_gripper_damage("truncated"), "ingested"),
    "tracker_zero_byte": (_gripper_damage("zero_byte"), "quarantined"),
    "tracker_bit_flipped": (_gripper_damage("bit_flipped"), None),
    "tracker_wrong_type": (_gripper_damage("wrong_type"), "quarantined"),
    "tracker_no_rows": (_no_pose_rows, "quarantined"),
    "tracker_never_valid": (_never_valid, "quarantined"),
    "tracker_unlisted": (_unlisted, "ingested"),
    **{f"json_{k}": (_file_damage("session.json", k, True), "quarantined") for k in KINDS},
}
NOT_FOUND_BY_VALIDATE = {"mp4_bit_flipped"}


@pytest.fixture(scope="module")
def sessions(good, tmp_path_factory) -> dict:
    """Every damaged variant as its own session (own session_id), beside a good one and a copy of
    the good one under its own id; validated and ingested once, as one batch each."""
    session, _, info = good
    root = tmp_path_factory.mktemp("damaged_sessions")
    folders, damaged = {}, {}
    for name, (apply, _) in SESSION_CASES.items():
        folder = root / name
        shutil.copytree(session, folder)
        doc = _doc(folder)
        doc["session_id"] = f"dmg-{name}"
        (folder / "session.json").write_text(json.dumps(doc, indent=2))
        damaged[name] = apply(folder)
        folders[name] = folder
    not_a_folder = root / "not_a_folder"
    not_a_folder.write_bytes(NOT_BINARY)
    empty = root / "empty_folder"
    empty.mkdir()
    batch = [session, *folders.values(), not_a_folder, empty]
    validate = run("validate", *batch)
    out = root / "out"
    ingest = run("ingest", *batch, "-o", out, "--offset-ms", info["offset_ms"])
    rows = {r["source"]: r for r in catalog.read_rows(out / catalog.SESSIONS_FILE)}
    return {
        "folders": folders,
        "damaged": damaged,
        "validate": validate,
        "ingest": ingest,
        "rows": rows,
        "out": out,
        "good": session,
        "special": {"not_a_folder": not_a_folder, "empty_folder": empty},
    }


def _validate_block(output: str, folder: Path) -> str:
    """The lines ``umi validate`` printed about ``folder``."""
    lines = output.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"{folder}:"))
    end = next(
        (i for i in range(start + 1, len(lines)) if not lines[i].startswith("  ")), len(lines)
    )
    return "\n".join(lines[start:end])


def test_validate_and_ingest_exit_codes_and_the_good_session(sessions):
    assert sessions["validate"].exit_code == 1
    assert sessions["ingest"].exit_code == 1
    good = _validate_block(sessions["validate"].output, sessions["good"])
    assert "valid raw session v1" in good
    row = sessions["rows"][str(sessions["good"])]
    assert row["status"] == "ingested" and row["episodes"]
    assert all((sessions["out"] / f"{e}.mcap").is_file() for e in row["episodes"])


@pytest.mark.parametrize("name", sorted(SESSION_CASES))
def test_damaged_session_file(sessions, name):
    folder, file = sessions["folders"][name], sessions["damaged"][name]
    block = _validate_block(sessions["validate"].output, folder)
    if name not in NOT_FOUND_BY_VALIDATE:
        assert "problem(s)" in block and str(file) in block, block
    row = sessions["rows"][str(folder)]
    expected = SESSION_CASES[name][1]
    if expected is not None:
        assert row["status"] == expected, row
    assert row["frames_in"] == row["frames_written"] + sum(json.loads(row["drops_json"]).values())
    if row["status"] == "quarantined":
        assert row["reason"] and not row["episodes"]
        record = sessions["out"] / "quarantine" / f"{row['session_id']}.json"
        assert json.loads(record.read_text())["reason"] == row["reason"]
        # The reason or its stored details name the damaged file.
        assert str(file) in row["reason"] + " ".join(row["notes"] or []), row
    else:
        assert row["episodes"], row


def test_timestamp_rows_that_are_no_frame_or_a_bad_counter_invent_no_frames(sessions, good):
    clean = good[2]["outcome"]
    for name in ("timestamps_bad_counter", "timestamps_junk_row"):
        row = sessions["rows"][str(sessions["folders"][name])]
        drops = json.loads(row["drops_json"])
        assert row["frames_in"] == clean.frames_in, (name, drops)
        assert drops.get("lost_on_rig", 0) == clean.drops.get("lost_on_rig", 0), (name, drops)
    drops = json.loads(
        sessions["rows"][str(sessions["folders"]["timestamps_bad_counter"])]["drops_json"]
    )
    assert drops["bad_counter"] == 1


def test_every_note_is_stored(sessions):
    row = sessions["rows"][str(sessions["folders"]["timestamps_bit_flipped"])]
    # One per damaged row: more than the five the summary prints, every one stored.
    assert sum(TS in n for n in row["notes"]) > 5, row["notes"]


@pytest.mark.parametrize("name", ["not_a_folder", "empty_folder"])
def test_a_session_folder_that_is_no_folder_or_empty(sessions, name):
    path = sessions["special"][name]
    assert "problem(s)" in _validate_block(sessions["validate"].output, path)
    row = sessions["rows"][str(path)]
    assert row["status"] == "quarantined" and str(path) in row["reason"]


def test_same_session_id_from_two_folders_is_quarantined_never_overwritten(good, tmp_path):
    session, _, info = good
    copy = tmp_path / "copy"
    shutil.copytree(session, copy)
    other = tmp_path / "other"  # the same id, other data
    shutil.copytree(session, other)
    with open(other / "events.csv", "a") as f:
        f.write("# a comment makes other bytes\n")
    out = tmp_path / "out"
    offset = ["--offset-ms", str(info["offset_ms"])]
    r = run("ingest", session, copy, "-o", out, *offset)
    assert r.exit_code == 1 and "already taken by" in r.output
    rows = catalog.read_rows(out / catalog.SESSIONS_FILE)
    assert [(x["source"], x["status"]) for x in rows] == [(str(session), "ingested")]
    episodes = sorted(p.name for p in out.glob("*.mcap"))
    assert episodes == sorted(f"{e}.mcap" for e in rows[0]["episodes"])
    records = list((out / "quarantine").glob("*.clash-*.json"))
    assert [json.loads(p.read_text())["source"] for p in records] == [str(copy)]
    # Against the folder's catalog: another source with other data is refused too ...
    r = run("ingest", other, "-o", out, *offset)
    assert r.exit_code == 1 and "already taken by" in r.output
    assert catalog.read_rows(out / catalog.SESSIONS_FILE) == rows
    # ... and the session that holds the id still resumes: unchanged, skipped.
    r = run("ingest", session, "-o", out, *offset)
    assert r.exit_code == 0 and "skipped" in r.output


# -- episode MCAPs: annotate, shard, qc detect, view, export -------------------------------------


@pytest.fixture(scope="module")
def damaged_episodes(good, tmp_path_factory) -> tuple[Path, str, dict[str, Path]]:
    """(folder, the good episode's id, {kind: damaged file}): one good labelled episode and every
    damaged variant of another, each under its own file name."""
    _, episodes, _ = good
    folder = tmp_path_factory.mktemp("damaged_episodes")
    first, second = sorted(episodes.glob("*.mcap"))[:2]
    shutil.copy(first, folder / first.name)
    shutil.copy(episodes / f"{first.stem}.labels.json", folder / f"{first.stem}.labels.json")
    files = {}
    for kind in KINDS:
        files[kind] = folder / f"{second.stem}_{kind}.mcap"
        shutil.copy(second, files[kind])
        damage(files[kind], kind, text=False)
    return folder, first.stem, files


UNREADABLE = ("truncated", "zero_byte", "wrong_type")  # a bit flip may land where nothing checks


def _names_every_unreadable(output: str, files: dict[str, Path]) -> None:
    text = " ".join(output.split())  # rich wraps long lines
    for kind in UNREADABLE:
        assert f"{files[kind]}: not a readable episode MCAP" in text, (kind, output)


@pytest.mark.parametrize("stage", ["tasks", "steps"])
def test_annotate_records_each_damaged_episode_and_labels_the_rest(damaged_episodes, stage):
    folder, good_id, files = damaged_episodes
    r = run("annotate", stage, folder)
    assert r.exit_code == 1
    _names_every_unreadable(r.output, files)
    assert "1 labelled" in r.output or "2 labelled" in r.output  # the bit flip may still read
    assert (folder / f"{good_id}.labels.json").is_file()


def test_shard_records_each_damaged_episode_and_shards_the_rest(damaged_episodes, tmp_path):
    folder, good_id, files = damaged_episodes
    r = run("shard", folder, "-o", tmp_path / "shards", "--split", "val=0")
    assert r.exit_code == 1
    _names_every_unreadable(r.output, files)
    manifest = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    entry = next(e for e in manifest["episodes"] if e["episode"] == good_id)
    assert entry["frames"] > 0 and entry["arms"], entry  # read and accounted for, frame by frame
    failed = {f["episode"] for f in manifest["failed"]}
    assert good_id not in failed
    assert {files[k].stem for k in UNREADABLE} <= failed


def test_qc_detect_records_each_damaged_episode_and_checks_the_rest(damaged_episodes, tmp_path):
    folder, good_id, files = damaged_episodes
    work = tmp_path / "qc"
    shutil.copytree(folder, work)
    r = run("qc", "detect", work)
    assert r.exit_code == 1
    _names_every_unreadable(r.output, {k: work / p.name for k, p in files.items()})
    checked = pq.read_table(work / catalog.QC_EPISODES_FILE).column("episode_id").to_pylist()
    assert good_id in checked


@pytest.mark.parametrize("kind", UNREADABLE)
def test_view_and_export_refuse_a_damaged_episode_by_name(damaged_episodes, tmp_path, kind):
    _, _, files = damaged_episodes
    r = run("view", files[kind], "-o", tmp_path / "v.rrd")
    assert r.exit_code == 2 and f"error: {files[kind]}: not a" in r.output  # what is wrong
    assert not (tmp_path / "v.rrd").exists()
    r = run("export", "lerobot", files[kind], "-o", tmp_path / "lerobot")
    assert r.exit_code == 2 and str(files[kind]) in " ".join(r.output.split())
    assert not (tmp_path / "lerobot").exists()


@pytest.mark.parametrize("kind", KINDS)
def test_a_damaged_labels_sidecar_fails_its_episode_only(good, tmp_path, kind):
    _, episodes, _ = good
    first, second = sorted(episodes.glob("*.mcap"))[:2]
    for ep in (first, second):
        shutil.copy(ep, tmp_path / ep.name)
        shutil.copy(ep.with_suffix(".labels.json"), tmp_path / f"{ep.stem}.labels.json")
    broken = tmp_path / f"{second.stem}.labels.json"
    damage(broken, kind, text=True)
    shards = tmp_path / "shards"
    r = run(
        "shard", tmp_path / first.name, tmp_path / second.name, "-o", shards, "--split", "val=0"
    )
    assert r.exit_code == 1 and str(broken) in " ".join(r.output.split())
    manifest = json.loads((shards / "manifest.json").read_text())
    entry = next(e for e in manifest["episodes"] if e["episode"] == first.stem)
    assert entry["frames"] > 0 and entry["arms"], entry
    assert [f["episode"] for f in manifest["failed"]] == [second.stem]
    r = run("annotate", "steps", tmp_path / first.name, tmp_path / second.name)
    assert r.exit_code == 1 and str(broken) in " ".join(r.output.split())
    assert "1 labelled" in r.output


# -- outputs that cannot be written, and usage ---------------------------------------------------


@pytest.fixture
def a_file(tmp_path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("not a folder\n")
    return path


def test_a_file_where_an_output_folder_belongs(good, a_file, tmp_path):
    session, episodes, _ = good
    episode = sorted(episodes.glob("*.mcap"))[0]
    cases = [
        ("ingest", session, "-o", a_file),
        ("shard", episodes, "-o", a_file),
        ("shard", episodes, "-o", a_file / "below"),
        ("simulate", "-o", a_file),
        ("tokenizer", "train", episodes, "-o", a_file),
        ("annotate", "tasks", episode, "--labels-dir", a_file),
        ("qc", "report", episodes, "-o", tmp_path),
        ("qc", "report", episodes, "-o", a_file / "report.html"),
        ("view", episode, "-o", tmp_path),
        ("view", episode, "--save", a_file / "v.rrd"),
    ]
    for args in cases:
        r = run(*args)
        assert r.exit_code == 2 and "cannot write" in r.output, (args, r.output)
        assert a_file.read_text() == "not a folder\n"


def test_small_usage_fixes(tmp_path):
    r = run("simulate", "--list-faults")
    assert r.exit_code == 0 and "truncated_video" in r.output
    r = run("qc", "detect", tmp_path)
    assert r.exit_code == 2 and "no episode .mcap files" in r.output
    r = run("catalog", "filter", "--help")
    assert "--no-ingest-flags" in r.output and "--no-no-" not in r.output
    train, test = tmp_path / "train.txt", tmp_path / "test.txt"
    train.write_text("pick up the red cup\n")
    test.write_text("pick up the red cup\nopen the drawer\n")
    r = run("annotate", "dedup", "--train", train, "--test", test)
    assert r.exit_code == 0 and "would remove" in r.output and "removed " not in r.output
    assert test.read_text() == "pick up the red cup\nopen the drawer\n"
