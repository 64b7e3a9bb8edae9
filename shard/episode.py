"""One episode -> its samples, spooled to disk: the unit of work that ``--jobs`` runs in parallel.

Which frames become samples (each frame is dropped for the first reason that applies, in order):

1. ``chunk_past_end``: ``t + 24 >= frame_count`` (no full chunk ``t+1 .. t+24``);
2. ``unlabelled``: no labels step covers ``t`` (or the episode has no sidecar: ``no_labels``);
3. ``invalid_pose``: some arm's pose is not valid at ``t`` (the chunk's reference) or at one of
   ``t+1 .. t+24``;
4. ``invalid_gripper``: some arm's gripper width is not valid at one of ``t+1 .. t+24``.

So the gripper-validity mask is the width validity of the 24 future steps, for every arm the episode
has, and a frame is kept only when both masks are all true. Invalid poses and widths are NaN in the
episode; they are replaced by identity / 0 before chunking, which only ever reaches frames that are
dropped. An absent arm (single-arm episode) gets ``schemas.actions``' filler and no mask.

Images: one streaming decode pass per camera (``iter_camera_frames`` over the kept frames), the
resize to 384 x 384 with ``cv2.INTER_AREA``, in that camera's own thread (``shard/prefetch.py``);
then left | right, JPEG at ``jpeg_quality``, in one more thread, while the caller tars the samples
before. The optional ``image_transform(side, rgb)`` hook runs before the resize, which then moves
to the JPEG's thread: the hook is called from one thread, in frame order, left then right. A missing
camera is a black half.

Every episode leaves ``SPOOL/E.actions.npy`` (its chunks, for the statistics) and ``SPOOL/E.json``
(its account, written last). With ``--jobs N > 1`` or ``--executor ray`` a worker (a task of
:func:`encode_group`: consecutive episodes of the shard order) also spools the samples to
``SPOOL/E.tar`` (in frame order, exact shard member bytes) for the writer to copy; with one job the
writer takes them straight from :func:`plan_samples`, so nothing is encoded or tarred twice.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from schemas import shard_format as S
from schemas.actions import ARMS, CHUNK_STEPS, action_chunks
from schemas.atomic import open_atomic, write_text_atomic
from schemas.episode_read import Episode, EpisodeReadError, iter_camera_frames, read_episode
from schemas.executor import Report
from schemas.labels import LabelsDocument, Step, load_labels
from schemas.problems import ValidationError
from schemas.shard_tar import ShardTarWriter
from schemas.versioning import SHARD, SchemaVersionError
from shard.prefetch import Prefetched, prefetched

__all__ = [
    "DROP_REASONS",
    "ImageTransform",
    "EpisodeJob",
    "EpisodePlan",
    "plan_episode",
    "plan_samples",
    "save_account",
    "encode_episode",
    "encode_group",
    "failed_account",
    "spool_paths",
    "encode_image",
    "encode_halves",
    "resize_half",
]

DROP_REASONS = (
    "chunk_past_end",
    "no_labels",
    "unlabelled",
    "invalid_pose",
    "invalid_gripper",
    "episode_failed",
)

ImageTransform = Callable[[str, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EpisodeJob:
    path: Path
    episode_id: str
    labels_path: Path | None  # None: no sidecar found
    spool: Path
    jpeg_quality: int = 90
    image_transform: ImageTransform | None = None


def spool_paths(spool: Path, episode_id: str) -> tuple[Path, Path, Path]:
    """(samples tar, actions npy, account json) of one episode's spool."""
    return (
        spool / f"{episode_id}.tar",
        spool / f"{episode_id}.actions.npy",
        spool / f"{episode_id}.json",
    )


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def resize_half(side: str, rgb: np.ndarray, transform: ImageTransform | None = None) -> np.ndarray:
    """One camera's frame (transformed, then) resized to 384 x 384 with ``INTER_AREA`` (RGB)."""
    if transform is not None:
        rgb = transform(side, rgb)
    size = S.CAMERA_SIZE_PX
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def encode_halves(halves: Sequence[np.ndarray | None], quality: int) -> bytes:
    """Resized halves (RGB, :data:`S.IMAGE_SIDE_ORDER`; None: a black half) -> the sample's JPEG.

    Each half is colour-converted straight into its place in the image (cv2 encodes BGR): one
    pass over the pixels instead of a stack and then a conversion of the stacked copy.
    """
    size = S.CAMERA_SIZE_PX
    bgr = np.zeros((size, size * len(halves), 3), np.uint8)
    for i, half in enumerate(halves):
        if half is not None:
            cv2.cvtColor(half, cv2.COLOR_RGB2BGR, dst=bgr[:, i * size : (i + 1) * size])
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def encode_image(
    images: dict[str, np.ndarray | None], quality: int, transform: ImageTransform | None = None
) -> bytes:
    """left | right, each (transformed, then) resized to 384 x 384, as JPEG bytes (RGB content)."""
    halves = []
    for side in S.IMAGE_SIDE_ORDER:
        rgb = images.get(side)
        halves.append(None if rgb is None else resize_half(side, rgb, transform))
    return encode_halves(halves, quality)


def _step_per_frame(labels: LabelsDocument, n: int) -> np.ndarray:
    """Index into ``labels.steps`` per frame, -1 where unlabelled (steps never overlap)."""
    idx = np.full(n, -1, dtype=np.int64)
    for i, step in enumerate(labels.steps):
        idx[step.frame_start : min(step.frame_end, n)] = i
    return idx


def _window_all(ok: np.ndarray, first: int, last: int) -> np.ndarray:
    """Per frame t: ``ok[t+first .. t+last]`` all true (False where the window leaves the array)."""
    n = ok.size
    bad = np.concatenate([[0], np.cumsum(~ok)])
    t = np.arange(n)
    lo, hi = t + first, t + last + 1
    inside = hi <= n
    out = np.zeros(n, dtype=bool)
    out[inside] = (bad[hi[inside]] - bad[lo[inside]]) == 0
    return out


def _augmented(step: Step) -> list[str]:
    texts = [step.sentence, *step.variants.rewrites, *step.variants.simplified]
    return list(dict.fromkeys(t for t in texts if t.strip()))


def failed_account(job: EpisodeJob, message: str, frames: int = 0) -> dict:
    """The account of an episode that gives no samples, and why."""
    return {
        "episode": job.episode_id,
        "file": job.path.name,
        "status": "failed",
        "error": message,
        "frames": frames,
        "samples": 0,
        "dropped": {"episode_failed": frames} if frames else {},
        "instructions": {},
        "instructions_augmented": {},
    }


def _plan(job: EpisodeJob):
    """(episode, labels, per-frame drop reason or None, step index per frame) or a failure dict."""
    try:
        ep = read_episode(job.path)
    except (EpisodeReadError, SchemaVersionError, OSError, ValueError) as exc:
        why = (
            str(exc) if str(job.path) in str(exc) else f"{job.path}: cannot read the episode: {exc}"
        )
        return failed_account(job, why)
    n = ep.n_frames
    labels: LabelsDocument | None = None
    if job.labels_path is not None:
        try:
            labels = load_labels(job.labels_path)
        except (ValidationError, SchemaVersionError, OSError) as exc:
            return failed_account(job, f"{job.labels_path}: invalid labels: {exc}", n)
        if labels.episode_id != ep.episode_id:
            return failed_account(
                job,
                f"{job.labels_path}: field 'episode_id': labels are for {labels.episode_id}, "
                f"the episode is {ep.episode_id}",
                n,
            )
        if labels.frame_count != n:
            return failed_account(
                job,
                f"{job.labels_path}: field 'frame_count': {labels.frame_count}, but "
                f"{job.path} has {n} frames",
                n,
            )
    reason = np.full(n, None, dtype=object)
    t = np.arange(n)
    step_idx = _step_per_frame(labels, n) if labels else np.full(n, -1)
    pose_ok = np.ones(n, bool)
    grip_ok = np.ones(n, bool)
    for arm in ep.arms.values():
        pose_ok &= _window_all(arm.pose_valid, 0, CHUNK_STEPS)
        grip_ok &= _window_all(arm.width_valid, 1, CHUNK_STEPS)
    # Assign the last-priority reason first so the earlier ones overwrite it.
    reason[~grip_ok] = "invalid_gripper"
    reason[~pose_ok] = "invalid_pose"
    reason[step_idx < 0] = "unlabelled" if labels else "no_labels"
    reason[t + CHUNK_STEPS >= n] = "chunk_past_end"
    return ep, labels, reason, step_idx


def _filled(arm) -> tuple[np.ndarray, np.ndarray]:
    T = arm.T_world_tcp.copy()
    T[~np.isfinite(T).all(axis=(1, 2))] = np.eye(4)
    w = np.where(np.isfinite(arm.width_m), arm.width_m, 0.0)
    return T, w


@dataclass
class EpisodePlan:
    """An episode's samples before the images: which frames, their chunks, meta and account."""

    job: EpisodeJob
    episode: Episode
    keep: np.ndarray  # frames that become samples, increasing
    chunks: np.ndarray  # (len(keep), 24, 20) float32
    metas: list[dict]
    result: dict  # the account (what SPOOL/E.json holds)


def plan_episode(job: EpisodeJob) -> EpisodePlan | dict:
    """Everything but the images; a failure account (dict) when the episode cannot be used."""
    planned = _plan(job)
    if isinstance(planned, dict):
        return planned
    ep, labels, reason, step_idx = planned
    keep = np.flatnonzero(reason == None)  # noqa: E711 (element-wise on an object array)
    arms = [a for a in ARMS if a in ep.arms]
    filled = {a: _filled(ep.arms[a]) for a in arms}
    none = (None, None)
    right, left = filled.get("right", none), filled.get("left", none)
    chunks = (
        action_chunks(right[0], right[1], left[0], left[1], keep)
        if keep.size
        else np.zeros((0, CHUNK_STEPS, 20), np.float32)
    )
    steps = labels.steps if labels else ()
    instructions, augmented = {}, {}
    for i in sorted(set(step_idx[keep].tolist())):
        key = S.instruction_key(ep.episode_id, steps[i].step_id)
        instructions[key] = steps[i].sentence
        augmented[key] = _augmented(steps[i])
    metas = []
    for t in keep.tolist():
        step = steps[step_idx[t]]
        metas.append(
            {
                "sub_task_instruction_key": S.instruction_key(ep.episode_id, step.step_id),
                "episode": ep.episode_id,
                "frame": t,
                "session": ep.session_id,
                "step_id": step.step_id,
                "clip_id": step.clip_id,
                "task_id": ep.task_id,
                "t_ns": int(ep.t_ns[t]),
                "schema_version": SHARD,
                "arms": arms,
                "T_world_tcp": {a: ep.arms[a].T_world_tcp[t].tolist() for a in arms},
                "width_m": {a: float(filled[a][1][t]) for a in arms},
            }
        )
    dropped: dict[str, int] = {}
    for r in reason[reason != None].tolist():  # noqa: E711
        dropped[r] = dropped.get(r, 0) + 1
    result = {
        "episode": ep.episode_id,
        "session": ep.session_id,
        "file": job.path.name,
        "status": "ok",
        "frames": ep.n_frames,
        "samples": int(keep.size),
        "arms": arms,
        "dropped": dict(sorted(dropped.items())),
        "instructions": instructions,
        "instructions_augmented": augmented,
    }
    return EpisodePlan(job, ep, keep, chunks, metas, result)


def _frames(plan: EpisodePlan, side: str, keep: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """(frame, image) of one camera, for its own thread: decoded, and resized there too unless
    there is an ``image_transform`` (a user's hook, called from one thread in frame order)."""
    ep = plan.episode
    resize = plan.job.image_transform is None
    for k, rgb in iter_camera_frames(ep.path, side, ep.t_ns, keep):
        yield k, resize_half(side, rgb) if resize else rgb


def _jpegs(plan: EpisodePlan, keep: np.ndarray) -> Iterator[bytes]:
    """The JPEG of each frame of ``keep``, in order (the halves of every camera, black where the
    episode has no such camera)."""
    ep, transform = plan.episode, plan.job.image_transform
    streams = {s: prefetched(_frames(plan, s, keep)) for s in S.IMAGE_SIDE_ORDER if s in ep.cameras}
    try:
        for t in keep.tolist():
            halves: list[np.ndarray | None] = []
            for s in S.IMAGE_SIDE_ORDER:
                if s not in streams:
                    halves.append(None)
                    continue
                got = next(streams[s], None)
                if got is None or got[0] != t:
                    raise EpisodeReadError(f"{ep.path}: {s} camera has no image for frame {t}")
                halves.append(got[1] if transform is None else resize_half(s, got[1], transform))
            yield encode_halves(halves, plan.job.jpeg_quality)
    finally:
        for stream in streams.values():
            stream.close()


def plan_samples(plan: EpisodePlan, skip: int = 0) -> Iterator[dict]:
    """The plan's samples from the ``skip``-th on, images decoded in one streaming pass per camera
    (the skipped frames' images are never converted or encoded).

    Three stages overlap (each of OpenCV's and PyAV's calls releases the GIL): every camera
    decodes (and resizes) in its own thread, one more thread JPEG-encodes the frames, and the
    caller builds and tars the samples; the bytes are the same as one thread doing it all in turn.
    The threads start here, before the first sample is asked for (``shard.prefetch``).
    """
    keep = plan.keep[skip:]
    return _samples(plan, keep, skip, prefetched(_jpegs(plan, keep)))


def _samples(plan: EpisodePlan, keep: np.ndarray, skip: int, jpegs: Prefetched) -> Iterator[dict]:
    ep = plan.episode
    try:
        for (j, t), jpeg in zip(enumerate(keep.tolist(), start=skip), jpegs, strict=True):
            yield {
                "__key__": S.sample_key(ep.episode_id, t),
                S.IMAGE_EXT: jpeg,
                S.ACTION_EXT: _npy(plan.chunks[j]),
                S.META_EXT: json.dumps(
                    plan.metas[j], sort_keys=True, separators=(",", ":")
                ).encode(),
            }
    finally:
        jpegs.close()


def save_account(plan: EpisodePlan | dict) -> dict:
    """Write SPOOL/E.actions.npy and SPOOL/E.json (last); returns the account."""
    if isinstance(plan, dict):
        job_spool = None
        result = plan
    else:
        job_spool, result = plan.job.spool, plan.result
    if job_spool is not None and not isinstance(plan, dict):
        _, actions_path, json_path = spool_paths(job_spool, result["episode"])
        with open_atomic(actions_path) as f:
            np.save(f, plan.chunks, allow_pickle=False)
        write_text_atomic(json_path, json.dumps(result, sort_keys=True))
    return result


def encode_episode(job: EpisodeJob) -> dict:
    """Spool one episode (samples tar, actions, account; module docstring): a ``--jobs`` worker."""
    tar_path, _, json_path = spool_paths(job.spool, job.episode_id)
    plan = plan_episode(job)
    if isinstance(plan, dict):
        write_text_atomic(json_path, json.dumps(plan, sort_keys=True))
        return plan
    with open_atomic(tar_path) as f:
        sink = ShardTarWriter(f)
        for sample in plan_samples(plan):
            sink.write(sample)
        sink.close()
    return save_account(plan)


def encode_group(jobs: tuple[EpisodeJob, ...], report: Report) -> list[dict]:
    """Spool a group of episodes (an executor's task under ``--jobs N > 1`` or ``--executor ray``);
    their accounts in order. An episode that raises gets a failure account; the others go on."""
    accounts = []
    for job in jobs:
        try:
            accounts.append(encode_episode(job))
        except Exception as exc:  # noqa: BLE001 - one damaged episode must not sink its group
            accounts.append(failed_account(job, f"{job.path}: {type(exc).__name__}: {exc}"))
    return accounts
