"""The ``umi`` command as a user runs it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from umi.cli import app

# Wide, plain output so that what a user reads is what the assertions read.
runner = CliRunner(env={"COLUMNS": "200", "NO_COLOR": "1", "TERM": "dumb"})
STAGES = (
    "simulate", "validate", "ingest", "calibrate", "annotate", "shard", "bounds", "verify",
    "tokenizer", "catalog", "qc", "view", "export", "demo",
)  # fmt: skip


def test_help_lists_every_stage():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for stage in STAGES:
        assert stage in result.output


def test_help_lists_stages_in_pipeline_order_without_importing_them():
    code = (
        "import sys; from typer.testing import CliRunner; from umi.cli import app; "
        "r = CliRunner().invoke(app, ['--help']); assert r.exit_code == 0, r.output; "
        "print(sorted(m for m in ('annotate', 'shard', 'tokenizer', 'curate', 'viewer', 'torch') "
        "if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", "umi --help imported stage packages"
    listed = runner.invoke(app, ["--help"]).output
    # The line each command is listed on (a summary may mention another command's name).
    first_words = [line.strip("│ ").split(" ", 1)[0] for line in listed.splitlines()]
    rows = [first_words.index(s) for s in STAGES]
    assert rows == sorted(rows)


@pytest.mark.parametrize(
    "stage", ["annotate", "shard", "bounds", "verify", "catalog", "qc", "export"]
)
def test_each_stage_explains_itself(stage):
    result = runner.invoke(app, [stage, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage: umi " + stage in result.output and "--install-completion" not in result.output


def test_console_script_is_installed():
    exe = shutil.which("umi") or str((sys.executable.rsplit("/", 1)[0]) + "/umi")
    done = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "simulate" in done.stdout


def test_simulate_then_validate(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, ["simulate", "-o", str(out), "--minutes", "0.1", "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert "right_camera frames" in result.output
    assert (out / "session.json").exists() and (out / "ground_truth" / "truth.json").exists()
    ok = runner.invoke(app, ["validate", str(out)])
    assert ok.exit_code == 0 and "valid raw session v1" in ok.output

    doc = json.loads((out / "session.json").read_text())
    doc["trackers"][0]["role"] = "third_hand"
    del doc["task"]["family"]
    (out / "session.json").write_text(json.dumps(doc))
    bad = runner.invoke(app, ["validate", str(out)])
    assert bad.exit_code == 1
    assert "$.trackers[0].role" in bad.output and "family" in bad.output


def test_simulate_refuses_bad_arguments(tmp_path):
    r = runner.invoke(app, ["simulate", "-o", str(tmp_path / "a"), "--fault", "melted_lens"])
    assert r.exit_code == 2 and "melted_lens" in r.output and "--list-faults" in r.output
    r = runner.invoke(app, ["simulate", "-o", str(tmp_path / "b"), "--resolution", "big"])
    assert r.exit_code == 2 and "WIDTHxHEIGHT" in r.output
    r = runner.invoke(app, ["simulate", "-o", str(tmp_path / "c"), "--task", "Z999"])
    assert r.exit_code == 2 and "Z999" in r.output
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "x").write_text("")
    # the old spelling, the folder as an argument, still works
    r = runner.invoke(app, ["simulate", str(tmp_path / "d"), "--minutes", "0.1"])
    assert r.exit_code == 2 and "not empty" in r.output
    r = runner.invoke(app, ["simulate", "--minutes", "0.1"])
    assert r.exit_code == 2 and "--out" in r.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_list_faults():
    r = runner.invoke(app, ["simulate", "--list-faults"])
    assert r.exit_code == 0 and "truncated_video" in r.output and "swapped_trackers" in r.output


def test_demo_writes_and_reports(tmp_path):
    args = ["demo", "--out", str(tmp_path / "d"), "--minutes", "0.5", "--tokenizer-steps", "10"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "raw session v1 (validated)" in r.output
    assert "episode(s), MCAP v1 (ingested)" in r.output
    d = tmp_path / "d"
    assert (d / "session" / "session.json").exists()
    assert (d / "episodes" / "episodes.parquet").exists()
    assert list((d / "labels").glob("*.labels.json"))
    assert list((d / "shards").glob("shard-*.tar")) and (d / "shards" / "manifest.json").exists()
    manifest = json.loads((d / "shards" / "manifest.json").read_text())
    assert manifest["tokenizer"] is not None, "the demo's tokenizer encoded the shards"
    assert (d / "tokenizer" / "model.safetensors").exists() and (
        d / "tokenizer" / "config.json"
    ).exists()
    assert (d / "qc.html").stat().st_size > 0 and (d / "demo.rrd").stat().st_size > 0
    verify = subprocess.run(
        [str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(d / "demo.rrd")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_calibrate_command_writes_an_accepted_calibration(tmp_path):
    rec = tmp_path / "cal"
    r = runner.invoke(app, ["simulate", "-o", str(rec), "--calibration", "--seed", "4"])
    assert r.exit_code == 0, r.output
    target = simulate_short(tmp_path / "s", seed=4)
    before = json.loads((target / "session.json").read_text())
    r = runner.invoke(app, ["calibrate", str(rec), "--write-to", str(target)])
    assert r.exit_code == 0, r.output
    assert "accepted" in r.output and "wrote the extrinsics" in r.output
    after = json.loads((target / "session.json").read_text())
    hashes = [t["extrinsics"]["calibration_hash"] for t in after["trackers"] if "extrinsics" in t]
    assert hashes and hashes != [
        t["extrinsics"]["calibration_hash"] for t in before["trackers"] if "extrinsics" in t
    ]
    assert runner.invoke(app, ["validate", str(target)]).exit_code == 0


def simulate_short(path, seed):
    from umi_sim.session import SimConfig, simulate

    return simulate(path, SimConfig(seed=seed, minutes=0.1)).session_dir


def test_calibrate_on_a_bad_recording_is_a_clear_error(tmp_path, valid_session_dir):
    """A shell's view: one ``error:`` line on stderr, exit 2, never a traceback."""
    exe = shutil.which("umi") or str(Path(sys.executable).parent / "umi")
    empty = tmp_path / "empty"
    empty.mkdir()
    for recording, message in (
        (empty, "session.json not found"),
        (tmp_path / "missing", "session.json not found"),
        (valid_session_dir, "not a calibration recording"),  # a normal session
    ):
        done = subprocess.run(
            [exe, "calibrate", str(recording)],
            capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "300"},
        )  # fmt: skip
        assert done.returncode == 2, done.stderr
        assert done.stderr.startswith("error: ") and message in done.stderr
        assert "Traceback" not in done.stderr and not done.stdout


def test_user_errors_exit_2_in_one_line_and_bugs_exit_70_with_a_traceback(tmp_path):
    import typer

    from schemas.cli import EXIT_BUG, EXIT_USAGE, user_errors
    from schemas.errors import UserError

    cli = typer.Typer()

    @cli.command()
    @user_errors
    def run(what: str) -> None:
        if what == "bad-input":
            raise UserError(f"{tmp_path / 'x.json'}: line 3, field 'fps': not a number")
        if what == "missing-file":
            (tmp_path / "none.txt").read_text()
        if what == "exit":
            raise typer.Exit(1)
        raise KeyError(what)  # a bug: no user input could have caused it

    r = runner.invoke(cli, ["bad-input"])
    assert r.exit_code == EXIT_USAGE
    assert r.output == f"error: {tmp_path / 'x.json'}: line 3, field 'fps': not a number\n"
    r = runner.invoke(cli, ["missing-file"])
    assert r.exit_code == EXIT_USAGE and "none.txt" in r.output and "Traceback" not in r.output
    assert runner.invoke(cli, ["exit"]).exit_code == 1
    r = runner.invoke(cli, ["oops"])
    assert r.exit_code == EXIT_BUG and "Traceback" in r.output and "KeyError: 'oops'" in r.output
    assert "a bug" in r.output
