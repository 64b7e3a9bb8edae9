# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""umi shard / umi bounds through typer's CliRunner, and schemas.action_bounds."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import typer
from test_shard_support import labelled_episodes, written_shards  # noqa: F401 (fixtures)
from typer.testing import CliRunner

from schemas import shard_format as S
from schemas.action_bounds import StatsError, bounds_cover, load_stats
from shard import cli

runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})


def test_cli_writes_small_shards_and_calls_the_tokenizer_it_is_given(labelled_episodes, tmp_path):
    _, episodes, labels = labelled_episodes
    seen = []
    joined = typer.Typer()
    joined.command()(
        cli.make_shard_command(tokenize=lambda ckpt, out, allow: seen.append((ckpt, out, allow)))
    )
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    out = tmp_path / "shards"
    args = [str(episodes), "-o", str(out), "--labels-dir", str(labels), "--split", "val=0"]
    args += ["--where", "frames<=100", "--jpeg-quality", "80", "--tokenizer", str(ckpt)]
    result = runner.invoke(joined, args)
    assert result.exit_code == 0, result.output
    assert "dropped: chunk_past_end" in result.output and "filtered" in result.output
    assert seen == [(ckpt, out, False)]
    # --allow-out-of-range reaches the tokenizer (it decides what to refuse)
    result = runner.invoke(
        joined, [*args[:2], str(tmp_path / "s2"), *args[3:], "--allow-out-of-range"]
    )
    assert result.exit_code == 0, result.output
    assert seen[-1] == (ckpt, tmp_path / "s2", True)
    m = json.loads((out / S.MANIFEST_FILE).read_text())
    assert m["image"]["jpeg_quality"] == 80 and m["num_samples"] > 0 and m["tokenizer"] is None

    for bad, message in (
        (["--where", "colour=red"], "unknown column"),
        (["--split", "val=2"], "--split"),
        (["--shard-bytes", "lots"], "--shard-bytes"),
    ):
        r = runner.invoke(cli.app, ["shard", str(episodes), "-o", str(tmp_path / "x"), *bad])
        assert r.exit_code == 2 and message in r.output, r.output
    r = runner.invoke(cli.app, ["shard", str(tmp_path / "missing"), "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "no such file" in r.output
    # this stage alone has neither the tokenizer nor the face blurrer: it says so, exit 2
    for option in (["--tokenizer", str(ckpt)], ["--blur-faces"]):
        r = runner.invoke(cli.app, ["shard", str(episodes), "-o", str(tmp_path / "z"), *option])
        assert r.exit_code == 2 and "built without" in r.output and "umi shard" in r.output

    # no labels at all: every frame is dropped with a reason, and the run says it wrote nothing
    r = runner.invoke(
        cli.app, ["shard", str(episodes), "-o", str(tmp_path / "y"), "--where", "frames<=30"]
    )
    assert r.exit_code == 1 and "no_labels" in r.output


def test_bounds_cover_and_command(written_shards, tmp_path):
    out, _ = written_shards
    data, _ = load_stats(out)
    assert data.val_action is not None
    train_only = replace(data, val_action=None)
    assert bounds_cover(train_only, train_only) == []
    # the shards' own training limits need not cover their validation split; the check says so
    val_over = bounds_cover(train_only, data)
    assert val_over and all(p.field.startswith("val_action.") for p in val_over)
    limits = {
        k: tuple(map(pick, getattr(data.action, k), getattr(data.val_action, k)))
        for k, pick in (("min", min), ("max", max))
    }
    covering = replace(data, action=replace(data.action, **limits))
    assert bounds_cover(covering, data) == []
    lo, hi = list(covering.action.min), list(covering.action.max)
    hi[0] = data.action.max[0] - 0.01  # right x
    lo[19] = data.action.min[19] + 0.005  # left gripper
    hi[4] = -5.0  # a rotation dim: not normalised, not compared
    trained = replace(covering, action=replace(covering.action, min=tuple(lo), max=tuple(hi)))
    problems = bounds_cover(trained, data)
    assert {(p.where, p.field) for p in problems} >= {
        ("dim 0 (right.pos.x)", "action.max"),
        ("dim 19 (left.gripper)", "action.min"),
    }
    assert not any("dim 4 " in p.where for p in problems)

    ckpt = tmp_path / "tok"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(
        json.dumps({"stats": covering.to_json(), "depths": [6, 2, 1]})
    )
    r = runner.invoke(cli.app, ["bounds", str(ckpt), str(out)])
    assert r.exit_code == 0 and "covered" in r.output, r.output
    (ckpt / "config.json").write_text(json.dumps({"stats": trained.to_json()}))
    r = runner.invoke(cli.app, ["bounds", str(ckpt), str(out)])
    assert r.exit_code == 1 and "right.pos.x" in r.output and "left.gripper" in r.output
    plain = tmp_path / "stats.json"
    plain.write_text(json.dumps(covering.to_json()))
    assert runner.invoke(cli.app, ["bounds", str(plain), str(out)]).exit_code == 0
    r = runner.invoke(cli.app, ["bounds", str(tmp_path / "none.json"), str(out)])
    assert r.exit_code == 2 and "none.json" in r.output
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(StatsError, match="no 'action'"):
        load_stats(tmp_path / "x.json")
