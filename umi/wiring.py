"""Commands that join two stages; only ``umi/`` may (a stage imports ``schemas/``, never another).

Each ``*_command()`` here is a factory that :data:`umi.lazy.STAGES` calls when the command runs:
it imports the stage that owns the command and hands it the other stage through that stage's own
factory, so nothing is set on a module and the joins exist in every process that runs ``umi``.

- ``umi shard --tokenizer CKPT``: the shard stage writes the shards, then the tokenizer adds
  ``action_token.npy`` to each (``tokenizer.encode_shards``), warning about samples outside the
  tokenizer's training bounds and refusing too many of them unless ``--allow-out-of-range``.
- ``umi shard --blur-faces``: the curate stage's face blurrer is the shard writer's image transform.
- ``umi view --tokenizer CKPT``: the viewer draws the chunk the tokens decode to beside the real one.
- ``umi simulate --realism human``: the simulated session's extrinsics are what the ingest stage's
  ``umi calibrate`` finds on a simulated calibration recording of the same rig
  (:func:`calibrate_extrinsics`; :func:`simulate_session` for benchmarks).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from umi_sim.calibration import CalibrationReport


def _tokenize(ckpt: Path, shards_dir: Path, allow_out_of_range: bool) -> None:
    from schemas.cli import console
    from schemas.errors import UserError
    from tokenizer.encode_shards import encode_shards, out_of_range_warning

    report = encode_shards(shards_dir, ckpt, allow_out_of_range=allow_out_of_range)
    warning = out_of_range_warning(report)
    if warning:
        console.print(f"[bold yellow]warning:[/] {warning}", highlight=False)
    if report.failed:  # shards left without tokens: not a silent success
        raise UserError(
            f"--tokenizer: {len(report.failed)} shard(s) not tokenized: "
            + "; ".join(f.error for f in report.failed)
        )


def _load_decoder(ckpt: Path):
    from tokenizer import Tokenizer

    return Tokenizer.load(ckpt).decode


def _face_blurrer():
    from curate.faces import FaceBlurrer

    return FaceBlurrer()


def shard_command() -> Callable[..., None]:
    """``umi shard`` with ``--tokenizer`` and ``--blur-faces`` joined to their stages."""
    from shard.cli import make_shard_command

    return make_shard_command(tokenize=_tokenize, face_blurrer=_face_blurrer)


def view_command() -> Callable[..., None]:
    """``umi view`` with ``--tokenizer`` joined to the tokenizer's decoder."""
    from viewer.cli import make_view_command

    return make_view_command(_load_decoder)


def calibrate_extrinsics(recording: Path, session: Path) -> CalibrationReport:
    """``umi calibrate RECORDING --write-to SESSION``, for the simulator
    (:data:`umi_sim.calibration.Calibrate`)."""
    from umi_ingest.calibration.calibrate import calibrate_session, write_calibration
    from umi_sim.calibration import CalibrationReport

    result = calibrate_session(recording)
    if result.accepted:
        write_calibration(session, result)
    return CalibrationReport(
        accepted=result.accepted,
        reason=result.reason,
        residual_mm={s: round(float(g.residual_mm), 4) for s, g in result.grippers.items()},
        residual_deg={s: round(float(g.residual_deg), 4) for s, g in result.grippers.items()},
    )


def simulate_session(out_dir: Path, config, progress=None):
    """:func:`umi_sim.session.simulate` with the calibration joined: what ``umi simulate`` writes."""
    from umi_sim.session import simulate

    return simulate(out_dir, config, progress=progress, calibrate=calibrate_extrinsics)


def simulate_command() -> Callable[..., None]:
    """``umi simulate`` with ``--realism human``'s extrinsics calibrated by ``umi calibrate``."""
    from umi_sim.cli import make_simulate_command

    return make_simulate_command(calibrate_extrinsics)
