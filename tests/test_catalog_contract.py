"""The catalog contract of schemas/: typed rows and schema_version in Parquet, the QC vocabulary and
thresholds, and the one filter language of `umi catalog filter --where` and `umi shard --where`."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from curate.catalog_query import Filter, filter_episodes, load_catalog
from curate.cli import catalog_app
from schemas import catalog
from schemas import catalog_filter as F
from schemas import qc as Q
from schemas.versioning import CATALOG
from shard.inputs import InputError, find_episodes, matches, parse_where

runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
PHOTOS = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "aruco_photos"


def _episode(i: int, **over) -> catalog.EpisodeRow:
    values = dict(
        episode_id=f"s{i // 2}_ep{i:04d}",
        session_id=f"s{i // 2}",
        path=f"s{i // 2}_ep{i:04d}.mcap",
        episode_index=i,
        site="lab-1" if i % 2 else "home 7",
        collector_id="c",
        task_id="pour",
        task_family="deformable",
        arms="right",
        frames=100 + 10 * i,
        duration_s=3.0 + i,
        t_start_ns=0,
        t_end_ns=1,
        pose_valid_fraction=0.9 + 0.02 * i,
        gripper_valid_fraction=1.0,
        max_pose_gap_ms=10.0,
        rejected_outliers=0,
        jitter_mm=0.5,
        tag_detection_rate=0.95,
        blur_score_min=10.0,
        frozen_frames=0,
        lost_frames=0,
        clock_offset_ms=1.0,
        clock_confidence=0.9,
        qc_flags=(),
        input_hash="sha256:x",
        software_version="0",
    )
    values.update(over)
    return catalog.EpisodeRow(**values)


@pytest.fixture
def folder(tmp_path):
    """A catalog folder: 4 episodes (empty .mcap files; the filters read only the catalog), QC run
    on the first three, episode 1 flagged swapped_grippers (error), episode 2 jitter (warning)."""
    rows = [_episode(0), _episode(1, qc_flags=("tag_detection",)), _episode(2), _episode(3)]
    catalog.upsert(
        tmp_path / catalog.EPISODES_FILE, catalog.EPISODE_COLUMNS, "episode_id", rows, set()
    )
    for r in rows:
        (tmp_path / r.path).write_bytes(b"")
    flags = [
        catalog.QcFlagRow(
            rows[1].episode_id, "swapped_grippers", "swapped", 0, 9, "error", 1.0, 0, 9
        ),
        catalog.QcFlagRow(rows[2].episode_id, "jitter", "jitter", 0, 9, "warning", 3.0, None, None),
    ]
    catalog.upsert(
        tmp_path / catalog.QC_FLAGS_FILE, catalog.QC_FLAG_COLUMNS, "episode_id", flags, set()
    )
    checked = [
        catalog.QcEpisodeRow(r.episode_id, tuple(Q.FLAG_NAMES), 0, "{}", "1.0") for r in rows[:3]
    ]
    catalog.upsert(
        tmp_path / catalog.QC_EPISODES_FILE,
        catalog.QC_EPISODE_COLUMNS,
        "episode_id",
        checked,
        set(),
    )
    return tmp_path, rows


# -- Parquet: typed rows, schema_version ----------------------------------------------------------
def test_every_table_carries_schema_version_and_rows_round_trip(folder):
    root, rows = folder
    for name in (catalog.EPISODES_FILE, catalog.QC_FLAGS_FILE, catalog.QC_EPISODES_FILE):
        assert catalog.read_version(root / name) == CATALOG
    back = catalog.read_records(root / catalog.EPISODES_FILE, catalog.EpisodeRow)
    assert back == rows
    table = catalog.to_table(rows, catalog.EPISODE_COLUMNS)
    assert catalog.from_table(table, catalog.EpisodeRow) == rows
    flags = catalog.read_records(root / catalog.QC_FLAGS_FILE, catalog.QcFlagRow)
    assert flags[1].t_start_ns is None and flags[0].severity == "error"


def test_newer_major_is_refused_naming_the_file(folder):
    root, _ = folder
    path = root / catalog.EPISODES_FILE
    table = pq.read_table(path)
    pq.write_table(table.replace_schema_metadata({b"schema_version": b"2.0"}), path)
    with pytest.raises(catalog.CatalogFormatError, match=r"episodes\.parquet.*2\.0"):
        catalog.read_rows(path)
    r = runner.invoke(catalog_app, ["list", str(root)])
    assert r.exit_code == 2 and "2.0" in r.output


def test_old_catalog_reads_with_todays_flag_names(tmp_path):
    """A table from before catalog 1.2: no schema_version, ingest's old flag names."""
    row = _episode(0).to_dict() | {"qc_flags": ["tag_detection_below_90pct", "pose_jitter"]}
    path = tmp_path / catalog.EPISODES_FILE
    pq.write_table(pa.Table.from_pylist([row], catalog.EPISODE_COLUMNS), path)
    assert catalog.read_version(path) is None
    assert catalog.read_rows(path)[0]["qc_flags"] == ["tag_detection", "jitter"]
    catalog.upsert(path, catalog.EPISODE_COLUMNS, "episode_id", [], set())  # rewritten: upgraded
    assert catalog.read_version(path) == CATALOG
    assert pq.read_table(path).to_pylist()[0]["qc_flags"] == ["tag_detection", "jitter"]


def test_a_row_missing_a_column_is_named():
    with pytest.raises(catalog.CatalogFormatError, match="frames"):
        catalog.EpisodeRow.from_dict(
            {k: v for k, v in _episode(0).to_dict().items() if k != "frames"}
        )


# -- QC vocabulary and thresholds -----------------------------------------------------------------
def test_one_vocabulary_and_one_threshold_per_measure():
    from curate import detect  # noqa: F401 - registers the detectors
    from curate.flags import CATALOG_DETECTORS, EPISODE_DETECTORS
    from viewer import raw_overlay, session

    assert set(EPISODE_DETECTORS) | set(CATALOG_DETECTORS) <= set(Q.FLAG_NAMES)
    assert set(Q.INGEST_FLAGS) <= set(Q.FLAG_NAMES)
    assert set(Q.LEGACY_FLAG_NAMES.values()) <= set(Q.FLAG_NAMES)
    # The viewer's two checks and curate's pose_jump call the same things jumps and flips.
    assert session.OUTLIER_M == raw_overlay.OUTLIER_M == Q.JUMP_M
    assert session.FLIP_DEG == Q.FLIP_DEG
    assert math.isclose(np.rad2deg(raw_overlay.OUTLIER_RAD), Q.FLIP_DEG)


def test_frozen_threshold_separates_repeats_from_real_moving_images():
    """What catalog_v1.md claims of FROZEN_CHANGE_GREY, on the real photos of the fixtures."""
    photos = sorted(PHOTOS.glob("*.jpg")) + sorted(PHOTOS.glob("*.png"))
    if not photos:
        pytest.skip(f"real fixtures not found at {PHOTOS}")
    for path in photos:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        h, w = gray.shape
        shift = 0.1 * w / Q.QC_IMAGE_WIDTH_PX  # 0.1 px of the QC copy
        moved = cv2.warpAffine(
            gray, np.float32([[1, 0, shift], [0, 1, 0]]), (w, h), borderMode=cv2.BORDER_REFLECT
        )
        a, b = Q.qc_image(gray), Q.qc_image(moved)
        assert a.shape[1] == Q.QC_IMAGE_WIDTH_PX
        change = np.array([np.nan, Q.frame_change(a, a), Q.frame_change(a, b)])
        assert change[2] > 2 * Q.FROZEN_CHANGE_GREY, path.name
        assert Q.frozen(change).tolist() == [False, True, False]


def test_moved_counts_2mm_or_0p3deg_and_not_nan():
    T = np.tile(np.eye(4), (5, 1, 1))
    T[2, 0, 3] = 0.0025  # 2.5 mm
    T[3] = T[2]
    T[4, :3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.deg2rad(0.5)]))[0]
    T[4, 0, 3] = 0.0025
    assert Q.moved(T).tolist() == [False, False, True, False, True]
    T[1] = np.nan
    assert not Q.moved(T)[1:3].any()


# -- The filter language --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text",
    [
        "pose_valid_fraction>=0.95,task_family=surface_interaction|deformable,site!=home-0007",
        "no_flag(swapped_grippers, severity=error) and qc_flags has tag_detection",
        "not (frames<10 or site in (a, 'b c')) and flag()",
    ],
)
def test_canonical_text_parses_to_itself(text):
    once = str(F.parse(text))
    assert str(F.parse(once)) == once


@pytest.mark.parametrize(
    "text, column, message",
    [
        ("pose_ok>=1", 1, "unknown column 'pose_ok'"),
        ("frames>=many", 9, "frames needs a number"),
        ("frames>=1 and", 14, "expected a column"),
        ("site > a", 6, "site is text"),
        ("(frames>1", 10, "expected ')'"),
        ("site='x", 6, "unterminated string"),
        ("flag(nope)", 6, "unknown QC flag 'nope'"),
        ("flag(severity=fatal)", 15, "severity must be one of"),
        ("__import__('os').system('true')", 1, "unknown function '__import__'"),
        ("frames>=1; rm -rf x", 10, "unexpected character ';'"),
    ],
)
def test_errors_name_the_column(text, column, message):
    with pytest.raises(F.FilterError, match=f"column {column}: .*{re.escape(message)}"):
        F.parse(text, "--where")


def test_flags_semantics(folder):
    root, rows = folder
    qc = F.load_qc(root)
    facts = [qc.facts(r.to_dict()) for r in rows]

    def keep(text):
        return [i for i, f in enumerate(facts) if F.parse(text).holds(f)]

    assert keep("flag(swapped_grippers)") == [1]
    assert keep("no_flag('swapped_grippers', severity='error')") == [0, 2]  # 3: never checked
    assert keep("not flag(swapped_grippers)") == [0, 2, 3]
    assert keep("flag(severity=warning)") == [2]
    assert keep("flag(*)") == [1, 2]
    assert keep("qc_flags has tag_detection_below_90pct") == [1]  # an old name, mapped
    assert keep("not qc_flags has *") == [0, 2, 3]
    assert keep("qc_flags!=tag_detection, frames>=110") == [2, 3]
    assert keep("site in ('home 7') or duration_s>5.5") == [0, 2, 3]
    why = F.parse("frames>=110, no_flag(swapped_grippers)").reasons(facts[0])
    assert why == ["frames>=110 (is 100)"]
    assert F.parse("no_flag(jitter)").reasons(facts[3]) == [
        "no_flag(jitter) (never checked by jitter)"
    ]


def test_catalog_filter_options_and_where_are_one_language(folder):
    root, rows = folder
    cat = load_catalog(root)
    f = Filter(min_duration_s=4.0, no_qc_errors=True, site=["lab-1", "home 7"])
    assert f.expression() == (
        "duration_s>=4.0 and site in (lab-1, 'home 7') and not flag(severity=error)"
    )
    kept, dropped = filter_episodes(cat, f)
    assert [r["episode_id"] for r in kept] == [rows[2].episode_id, rows[3].episode_id]
    assert filter_episodes(cat, f.expression())[0] == kept
    r = runner.invoke(
        catalog_app,
        ["filter", str(root), "--min-duration", "4", "--where", "no_flag(jitter)", "--ids"],
    )
    assert r.exit_code == 0, r.output
    assert r.output.split()[0] == rows[1].episode_id and rows[2].episode_id not in r.output
    r = runner.invoke(catalog_app, ["filter", str(root), "--where", "frames>>1"])
    assert r.exit_code == 2 and "column 8" in r.output


def test_shard_where_uses_the_catalogs_qc_flags(folder):
    root, rows = folder
    items = find_episodes([root / catalog.EPISODES_FILE])
    where = parse_where("no_flag(swapped_grippers, severity=error), frames<=120")
    qc: dict = {}
    verdict = {i.episode_id: matches(i, where, qc) for i in items}
    assert verdict[rows[0].episode_id] is None and verdict[rows[2].episode_id] is None
    assert "flagged: swapped_grippers (error)" in verdict[rows[1].episode_id]
    assert "never checked" in verdict[rows[3].episode_id]
    with pytest.raises(InputError, match="column 1: unknown column"):
        parse_where("colour=red")
