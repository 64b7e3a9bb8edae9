# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""Every ``umi`` subcommand that joins two stages, run as a user runs it: the installed ``umi``
executable in a subprocess, so that the joins ``umi/wiring.py`` makes are what a shell gets.

The shards are small (episodes of at most 100 frames, ``--where frames<=100``) and the tokenizer
is RDT2's layout with tiny widths, trained for two steps: enough to round-trip tokens, not to be
good at it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from test_shard_support import labelled_episodes, written_shards  # noqa: F401 (fixtures)
from test_tokenizer_helpers import tiny_config

from schemas import shard_format as S

SMALL = ["--where", "frames<=100", "--split", "val=0"]


def umi_exe() -> str:
    beside = Path(sys.executable).parent / "umi"
    return str(beside) if beside.is_file() else shutil.which("umi") or "umi"


def run_umi(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """``umi ARGS`` in a subprocess (PYTHONPATH inherited: it runs this checkout's code)."""
    env = {**os.environ, "COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb", **(env or {})}
    return subprocess.run(
        [umi_exe(), *map(str, args)], capture_output=True, text=True, env=env, timeout=600
    )


@pytest.fixture(scope="module")
def checkpoint(written_shards, tmp_path_factory) -> Path:
    """A tiny tokenizer trained (two steps) on the shared shards."""
    from tokenizer.config import TrainConfig
    from tokenizer.train import train

    shards, _ = written_shards
    ckpt = tmp_path_factory.mktemp("joins") / "tok"
    cfg = TrainConfig(steps=2, batch_size=16, warmup_steps=1, checkpoint_every=0, threads=1)
    train(shards, ckpt, tiny_config(), cfg, resume=False)
    return ckpt


@pytest.fixture(scope="module")
def tokenized_shards(labelled_episodes, checkpoint, tmp_path_factory):
    """``umi shard ... --tokenizer CKPT`` from a shell: (shards folder, the finished process)."""
    _, episodes, labels = labelled_episodes
    out = tmp_path_factory.mktemp("joins") / "shards"
    # The validation episodes may leave the training split's bounds: allowed, clamped, counted.
    done = run_umi(
        "shard", episodes, "-o", out, "--labels-dir", labels, *SMALL, "--tokenizer", checkpoint,
        "--allow-out-of-range",
    )  # fmt: skip
    return out, done


def test_shard_with_tokenizer_adds_tokens_to_every_sample(tokenized_shards):
    out, done = tokenized_shards
    assert done.returncode == 0, done.stdout + done.stderr
    manifest = json.loads((out / S.MANIFEST_FILE).read_text())
    assert manifest["tokenizer"] is not None and manifest["num_samples"] > 0
    counted = [e["tokenizer_out_of_range"]["samples"] for e in manifest["shards"]]
    assert len(counted) == len(manifest["shards"]) and all(0 <= n for n in counted)
    for shard in sorted(out.glob("shard-*.tar")):
        with tarfile.open(shard) as tar:
            names = tar.getnames()
        keys = {n.split(".", 1)[0] for n in names}
        assert {f"{k}.action_token.npy" for k in keys} <= set(names), shard


def test_view_with_tokenizer_draws_the_decoded_chunks(tokenized_shards, checkpoint, tmp_path):
    from test_view import Readback

    shards, _ = tokenized_shards
    rrd = tmp_path / "shards.rrd"
    done = run_umi("view", shards, "-o", rrd, "--tokenizer", checkpoint)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = Readback(rrd).rows
    assert rows["plots/token_error/right/position_mm"] > 0 and rows["action/left/decoded"] > 0


def test_shard_blur_faces_uses_the_face_blurrer(labelled_episodes, tmp_path):
    _, episodes, labels = labelled_episodes
    out = tmp_path / "shards"
    done = run_umi("shard", episodes, "-o", out, "--labels-dir", labels, *SMALL, "--blur-faces")
    assert done.returncode == 0, done.stdout + done.stderr
    manifest = json.loads((out / S.MANIFEST_FILE).read_text())
    assert manifest["options"]["image_transform"] == "curate.faces.FaceBlurrer"


def test_blur_faces_without_its_extra_names_the_extra(labelled_episodes, tmp_path):
    _, episodes, labels = labelled_episodes
    # An installation without scikit-image: a package of that name that fails to import.
    shim = tmp_path / "no_skimage" / "skimage"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ImportError('No module named skimage')\n")
    path = os.pathsep.join([str(shim.parent), os.environ.get("PYTHONPATH", "")])
    out = tmp_path / "shards"
    done = run_umi(
        "shard", episodes, "-o", out, "--labels-dir", labels, *SMALL, "--blur-faces",
        env={"PYTHONPATH": path},
    )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert "pip install 'umi-pipeline[privacy]'" in done.stderr
    assert "Traceback" not in done.stderr and not out.exists()


def test_shard_without_a_checkpoint_is_a_one_line_error(labelled_episodes, tmp_path):
    _, episodes, labels = labelled_episodes
    missing = tmp_path / "no_ckpt"
    done = run_umi("shard", episodes, "-o", tmp_path / "s", *SMALL, "--tokenizer", missing)
    assert done.returncode == 2
    assert done.stderr.strip() == f"error: --tokenizer: {missing}: no such checkpoint"
