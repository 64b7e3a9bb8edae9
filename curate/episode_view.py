"""What a detector sees of one episode: the shared reader's arrays, its catalog row, its metadata,
and (computed once, on demand) the image statistics of each camera.

Detectors never open files themselves, so a benchmark can inject a fault into the arrays or into
the decoded frames (``frame_hook``) and run the same code.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from curate.image_pass import FrameHook, ImageStats, image_stats
from schemas import mcap_format as M
from schemas.episode_read import Episode, read_episode
from schemas.intrinsics import Intrinsics, IntrinsicsError
from schemas.qc import frame_rate_hz


@dataclass
class EpisodeView:
    episode: Episode
    row: dict = field(default_factory=dict)  # the catalog row ({} when not in a catalog)
    frame_hook: FrameHook | None = None
    _images: dict[str, ImageStats] = field(default_factory=dict, repr=False)

    @classmethod
    def open(cls, path: Path, row: dict | None = None, frame_hook=None) -> EpisodeView:
        return cls(read_episode(path), dict(row or {}), frame_hook)

    @property
    def episode_id(self) -> str:
        # The file name, as the format names it ({episode_id}.mcap): a copy of a file under
        # another name is another catalog entry even though its metadata says the same id.
        return self.row.get("episode_id") or self.episode.path.stem

    @property
    def t_ns(self) -> np.ndarray:
        return self.episode.t_ns

    @property
    def n(self) -> int:
        return self.episode.n_frames

    @property
    def fps(self) -> float:
        """Frame rate from the median frame interval (30 Hz on the UMI rig)."""
        return frame_rate_hz(self.t_ns)

    def meta(self, record: str) -> dict[str, str]:
        return self.episode.metadata.get(record, {})

    def qc_flags_ingest(self) -> list[str]:
        try:
            return list(json.loads(self.meta(M.META_QC).get("flags", "[]")))
        except ValueError:
            return []

    def camera_name(self, side: str) -> str:
        return f"{side}_camera"

    def intrinsics(self, side: str) -> tuple[np.ndarray | None, int | None]:
        try:
            intr = Intrinsics.from_metadata(self.meta(M.META_CALIBRATION), self.camera_name(side))
        except IntrinsicsError:
            return None, None
        return intr.K, intr.width

    def T_tcp_camera(self, side: str) -> np.ndarray | None:
        cal = self.meta(M.META_CALIBRATION)
        T_tr_tcp = M.metadata_matrix(cal, f"{side}.T_tracker_tcp")
        T_tr_cam = M.metadata_matrix(cal, f"{side}.T_tracker_camera")
        if T_tr_tcp is None or T_tr_cam is None:
            return None
        return np.linalg.inv(T_tr_tcp) @ T_tr_cam

    def world_up(self) -> np.ndarray:
        """The world's vertical axis: +y in OpenVR's universe, +z in a static reference's frame
        (``mcap_episode_v1.md``, ``umi.calibration`` ``world_frame``)."""
        frame = self.meta(M.META_CALIBRATION).get("world_frame", "")
        return np.array([0.0, 1.0, 0.0]) if frame == "openvr_universe" else np.array([0, 0, 1.0])

    def images(self, side: str) -> ImageStats:
        if side not in self._images:
            K, width = self.intrinsics(side)
            self._images[side] = image_stats(
                self.episode.path, side, self.t_ns, K, width, hook=self.frame_hook
            )
        return self._images[side]
