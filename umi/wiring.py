"""Commands that join two stages; only the CLI may (a stage imports ``schemas/``, never another).

- ``umi shard --tokenizer CKPT``: the shard stage writes the shards, then the tokenizer adds
  ``action_token.npy`` to each (``tokenizer.encode_shards``).
- ``umi shard --blur-faces``: the curate stage's face blurrer is the shard writer's image transform.
- ``umi view --tokenizer CKPT``: the viewer draws the chunk the tokens decode to beside the real one.
"""

from __future__ import annotations

from pathlib import Path

import shard.cli
from viewer.cli import make_view_command


def _tokenize(ckpt: Path, shards_dir: Path) -> None:
    from tokenizer.encode_shards import encode_shards

    encode_shards(shards_dir, ckpt)


def _load_decoder(ckpt: Path):
    from tokenizer import Tokenizer

    return Tokenizer.load(ckpt).decode


def _face_blurrer():
    from curate.faces import FaceBlurrer

    return FaceBlurrer()


shard.cli.TOKENIZE = _tokenize
shard.cli.FACE_BLURRER = _face_blurrer
shard_command = shard.cli.shard_command
view_command = make_view_command(_load_decoder)
