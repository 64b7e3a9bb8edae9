"""Catalog queries and the `umi catalog` / `umi qc` CLI on the shared ingested session."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from curate.catalog_query import CatalogError, Filter, filter_episodes, load_catalog, summarize
from curate.cli import catalog_app, qc_app

runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})


@pytest.fixture(scope="module")
def episodes(sim_episodes, tmp_path_factory):
    """A writable copy of the shared episodes folder (qc detect writes beside the catalog)."""
    dst = tmp_path_factory.mktemp("curate") / "episodes"
    shutil.copytree(sim_episodes[1], dst)
    return dst


def test_summary_accounts_for_every_frame(episodes):
    cat = load_catalog(episodes)
    s = summarize(cat)
    n = len(list(episodes.glob("*.mcap")))
    assert s["episodes"] == len(cat.episodes) == n >= 3
    assert s["hours"] == pytest.approx(sum(r["duration_s"] for r in cat.episodes) / 3600)
    assert set(s["hours_by_task_family"]) == {cat.episodes[0]["task_family"]}
    dropped = sum(s["drop_reasons_frames"].values())
    assert s["frames_in"] == s["frames_written"] + dropped
    assert 0 < s["raw_used_fraction"] < 1


def test_filter_keeps_and_explains(episodes):
    cat = load_catalog(episodes)
    durations = sorted(r["duration_s"] for r in cat.episodes)
    kept, dropped = filter_episodes(cat, Filter(min_duration_s=durations[1]))
    assert len(kept) == sum(d >= durations[1] for d in durations) == len(durations) - 1
    assert "duration_s" in next(iter(dropped.values()))[0]
    kept, dropped = filter_episodes(cat, Filter(task_family=["no_such_family"]))
    assert not kept and len(dropped) == len(durations)


def test_cli_list_filter_summary(episodes):
    r = runner.invoke(catalog_app, ["list", str(episodes), "--json"])
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in r.output.splitlines() if line.startswith("{")]
    n = len(rows)
    assert n == len(list(episodes.glob("*.mcap")))
    r = runner.invoke(catalog_app, ["filter", str(episodes), "--min-duration", "1e6", "--ids"])
    assert r.exit_code == 0 and f"{n} in = 0 kept + {n} dropped" in r.output
    r = runner.invoke(catalog_app, ["summary", str(episodes), "--json"])
    assert json.loads(r.output)["episodes"] == n


def test_cli_bad_catalog_is_exit_2(tmp_path):
    r = runner.invoke(catalog_app, ["summary", str(tmp_path)])
    assert r.exit_code == 2 and "episodes.parquet" in r.output
    with pytest.raises(CatalogError):
        load_catalog(tmp_path / "episodes.parquet")
    r = runner.invoke(qc_app, ["detect", str(tmp_path / "nope.txt")])
    assert r.exit_code == 2


def test_qc_detect_then_report(episodes, tmp_path):
    r = runner.invoke(qc_app, ["detect", str(episodes)])
    assert r.exit_code == 0, r.output
    n = len(list(episodes.glob("*.mcap")))
    assert f"{n} episodes in = {n} checked" in r.output
    import pyarrow.parquet as pq

    first = pq.read_table(episodes / "qc_episodes.parquet").to_pylist()
    flags1 = pq.read_table(episodes / "qc_flags.parquet").num_rows
    # Re-running replaces, never duplicates (a partial run keeps the other detectors' flags).
    r = runner.invoke(qc_app, ["detect", str(episodes), "--detector", "tracking_loss"])
    assert r.exit_code == 0
    assert len(pq.read_table(episodes / "qc_episodes.parquet").to_pylist()) == len(first) == n
    assert pq.read_table(episodes / "qc_flags.parquet").num_rows == flags1
    # A clean simulated session raises no error-severity flag.
    errors = [
        f
        for f in pq.read_table(episodes / "qc_flags.parquet").to_pylist()
        if f["severity"] == "error"
    ]
    assert not errors, errors
    out = tmp_path / "qc.html"
    r = runner.invoke(qc_app, ["report", str(episodes), "-o", str(out)])
    assert r.exit_code == 0, r.output
    text = out.read_text()
    assert text.count("data:image/png;base64,") >= n + 1  # distributions + timelines
    assert "src='http" not in text and 'src="http' not in text
    one = tmp_path / "one.html"
    mcap = sorted(episodes.glob("*.mcap"))[0]
    assert runner.invoke(qc_app, ["report", str(mcap), "-o", str(one)]).exit_code == 0
    assert mcap.stem in one.read_text()
