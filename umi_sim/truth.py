"""The ground-truth folder of a simulated session: what really happened, for tests and benchmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umi_sim.files import as_list, write_json
from umi_sim.rig import Rig
from umi_sim.task import Script

SIM_VERSION = "1.0"

HUMAN_README = (
    "\n## Realism `human`: how the steps are labelled\n\n"
    "As a person labels the video (docs/sim_realism.md): a failed grasp and its re-grasp are one "
    "`grasp` step; a corrective sub-move belongs to the step whose target it corrects; a pause "
    "belongs to the step it interrupts; a within-hand re-grasp belongs to the step that holds the "
    "object; a hand that comes over to steady the work does not make a step `both`; between two "
    "overlapping steps the boundary is the middle of the overlap. One START..STOP may hold 1-4 "
    "clips; time between clips, and between START/STOP and the task, is in no clip. "
    "`truth.json` `realism` lists every effect drawn, each tracker's noise figures (`trackers`), "
    "each camera's lens (`cameras`, as session.json states it) and how the extrinsics in "
    "session.json were calibrated and how far they are from the true ones (`extrinsics`).\n"
)


def write_truth(
    gt: Path, cfg, script: Script, frames, rig: Rig, host_epoch_ns, truth, logs
) -> None:
    gt.mkdir()
    (gt / "trackers").mkdir()
    (gt / "README.md").write_text(
        "# Ground truth of a simulated session\n\nWritten by `umi simulate` for tests and benchmarks. "
        "No pipeline stage may read this folder: a real recording has none.\n\n"
        "- `truth.json`: clock offsets, frames, true tracker roles, faults, task clips and steps.\n"
        "- `<side>_camera.npz`: per video frame (in video order): `frame_counter`, "
        "`t_exposure_host_ns`, `T_world_tcp`, `T_world_camera` (N,4,4), `width_m`, "
        "`tags_visible`; and `dropped_counters`.\n"
        "- `trackers/<serial>.npz`: per log row (in file order): `host_time_ns`, `true_time_ns`, "
        "`T_universe_tracker_true` (N,4,4), `kind` (0 normal, 1 outlier, 2 dropout, 3 duplicate, "
        "4 out of order, 5 injected fault).\n"
        + (HUMAN_README if getattr(cfg, "realism", "clean") == "human" else "")
    )
    for side, ft in frames.items():
        extra = truth.pop(f"_frames_{side}")
        np.savez(
            gt / f"{side}_camera.npz",
            frame_counter=ft.frame_counter,
            t_exposure_host_ns=host_epoch_ns + np.round(ft.exposure_s * 1e9).astype(np.int64),
            dropped_counters=ft.dropped_counters,
            **extra,
        )
    for serial, log in logs.items():
        np.savez(
            gt / "trackers" / f"{serial}.npz",
            host_time_ns=log.host_time_ns,
            true_time_ns=host_epoch_ns + np.round(log.true_time_s * 1e9).astype(np.int64),
            T_universe_tracker_true=log.true_T_universe_tracker,
            kind=log.kind,
        )

    def frame_range(side: str, t0: float, t1: float) -> list[int]:
        e = frames[side].exposure_s
        return [int(np.searchsorted(e, t0)), int(np.searchsorted(e, t1))]

    def ns(t: float) -> int:
        return host_epoch_ns + int(round(t * 1e9))

    sensors = truth.pop("realism", {})  # what the session drew for its sensors
    truth.update(
        {
            "simulator_version": SIM_VERSION,
            "seed": cfg.seed,
            "config": {
                **cfg.__dict__,
                "faults": list(cfg.faults),
                "resolution": list(cfg.resolution),
            },
            "host_epoch_ns": host_epoch_ns,
            "T_universe_world": as_list(rig.T_universe_world),
            "T_world_table": as_list(rig.T_world_table),
            "frame_ranges": "[start, end) indices into the video (= timestamps file rows)",
            "clips": [
                {
                    "task_id": c.task_id,
                    "instruction": c.instruction,
                    "t_start_ns": ns(c.t_start_s),
                    "t_end_ns": ns(c.t_end_s),
                    "frames": {
                        f"{s}_camera": frame_range(s, c.t_start_s, c.t_end_s) for s in frames
                    },
                }
                for c in script.clips
            ],
            "steps": [
                {
                    "clip": s.clip_index,
                    "primitive": s.primitive,
                    "hand": s.hand,
                    "object": s.object,
                    "t_start_ns": ns(s.t_start_s),
                    "t_end_ns": ns(s.t_end_s),
                    "frames": {
                        f"{side}_camera": frame_range(side, s.t_start_s, s.t_end_s)
                        for side in frames
                    },
                }
                for s in script.steps
            ],
            "events": [{"host_time_ns": ns(t), "event": e} for t, e in script.events],
            "realism": {
                "level": getattr(cfg, "realism", "clean"),
                "meaning": "each effect drawn (docs/sim_realism.md); t_s: seconds since the "
                "host epoch; step: index into steps (null while the hand is idle)",
                **({"params": script.realism_params} if script.realism_params else {}),
                **({"episodes": [e.__dict__ for e in script.episodes]} if script.episodes else {}),
                **sensors,
                "effects": [
                    {
                        "effect": e.effect,
                        "side": e.side,
                        "t_s": e.t_s,
                        "t_ns": ns(e.t_s),
                        "step": e.step,
                        **e.figures,
                    }
                    for e in script.effects
                ],
            },
        }
    )
    write_json(gt / "truth.json", truth)
