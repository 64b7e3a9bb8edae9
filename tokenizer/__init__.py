"""tokenizer stage: RDT2's RVQ action tokenizer (train, evaluate, encode shards, export).

Raw ``(24, 20)`` action chunks become 27 int16 tokens (``schemas/external_v1.md`` section 5) and
back; FAST and uniform binning are the baselines (section 6). Entry points: :class:`Tokenizer`
(Python API), :func:`tokenizer.train.train`, :func:`tokenizer.encode_shards.encode_shards`,
``tokenizer.cli.app``.
"""

from tokenizer.api import (
    Encoded,
    OutOfRangeWarning,
    TokenError,
    Tokenizer,
    from_vlm_ids,
    to_vlm_ids,
)
from tokenizer.config import ConfigMismatchError, ModelConfig, QuantizerConfig, TrainConfig

__all__ = [
    "Tokenizer",
    "TokenError",
    "Encoded",
    "OutOfRangeWarning",
    "to_vlm_ids",
    "from_vlm_ids",
    "ModelConfig",
    "QuantizerConfig",
    "TrainConfig",
    "ConfigMismatchError",
]
