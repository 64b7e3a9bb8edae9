"""Run the QC detectors over episodes and keep their flags in the catalog folder.

``qc_flags.parquet`` (one row per flag) and ``qc_episodes.parquet`` (one row per episode checked,
with its features for the catalog detectors) sit beside ``episodes.parquet``
(``schemas/catalog_v1.md``). Both are upserted by ``episode_id`` atomically: re-checking an episode
replaces its rows, never duplicates them; flags of a catalog detector (duplicates, stuck gripper)
are recomputed over every checked episode of the folder on each run.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Importing the detector modules registers them.
from curate import detect_duplicate, detect_gripper, detect_image, detect_pose, detect_swap  # noqa: F401
from curate.episode_view import EpisodeView
from curate.flags import CATALOG_DETECTORS, EPISODE_DETECTORS, FEATURES, NEEDS_IMAGES, Flag
from schemas import catalog
from schemas.episode_read import EpisodeReadError
from schemas.errors import UserError
from schemas.executor import Executor, ExecutorOptions, Report, TaskFailed

DETECTOR_NAMES = (*EPISODE_DETECTORS, *CATALOG_DETECTORS)


@dataclass
class EpisodeResult:
    episode_id: str
    flags: list[Flag] = field(default_factory=list)
    features: dict = field(default_factory=dict)
    error: str = ""


def check_episode(view: EpisodeView, detectors: Iterable[str] | None = None) -> EpisodeResult:
    """Every episode detector (or those named) and every feature on one episode."""
    names = list(detectors or EPISODE_DETECTORS)
    flags: list[Flag] = []
    for name in names:
        if name in EPISODE_DETECTORS:
            flags += EPISODE_DETECTORS[name](view)
    # Image features only when the images are decoded anyway (an image detector runs).
    images = any(n in NEEDS_IMAGES for n in names)
    feats = {n: fn(view) for n, fn in FEATURES.items() if images or n not in NEEDS_IMAGES}
    feats.update(
        session_id=view.episode.session_id or view.row.get("session_id", ""),
        frames=view.n,
        episode_index=view.row.get("episode_index"),
        input_hash=view.row.get("input_hash") or view.meta("umi.session").get("input_hash", ""),
    )
    return EpisodeResult(view.episode_id, flags, feats)


def catalog_flags(features: dict[str, dict], detectors=None) -> dict[str, list[Flag]]:
    out: dict[str, list[Flag]] = {}
    for name, fn in CATALOG_DETECTORS.items():
        if detectors and name not in detectors:
            continue
        for eid, flags in fn(features).items():
            out.setdefault(eid, []).extend(flags)
    return out


def flag_rows(
    episode_id: str, flags: list[Flag], t_ns: np.ndarray | None = None
) -> list[catalog.QcFlagRow]:
    """The qc_flags.parquet rows of ``flags``; with ``t_ns`` (the episode's frame times), each
    carries its first and last flagged frame's time."""
    rows = []
    for f in flags:
        t_start = t_end = None
        if t_ns is not None and len(t_ns):
            t_start = int(t_ns[min(f.frame_start, len(t_ns) - 1)])
            t_end = int(t_ns[min(max(f.frame_end - 1, 0), len(t_ns) - 1)])
        rows.append(
            catalog.QcFlagRow(
                episode_id=episode_id,
                detector=f.detector,
                reason=f.reason,
                frame_start=f.frame_start,
                frame_end=f.frame_end,
                severity=f.severity,
                value=f.value,
                t_start_ns=t_start,
                t_end_ns=t_end,
            )
        )
    return rows


def _stored_flags(path: Path) -> list[catalog.QcFlagRow]:
    return [
        catalog.QcFlagRow.from_dict(r, f"{path}: row {i}")
        for i, r in enumerate(catalog.read_rows(path))
    ]


@dataclass
class DetectReport:
    checked: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # path -> reason
    flags: dict[str, list[Flag]] = field(default_factory=dict)


def find_episodes(paths: list[Path]) -> list[tuple[Path, Path]]:
    """``(catalog folder, episode path)`` for each MCAP among ``paths`` (files, or folders of them)."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            out += [(p, f) for f in sorted(p.glob("*.mcap"))]
        elif p.suffix == ".mcap":
            out.append((p.parent, p))
        elif p.name == catalog.EPISODES_FILE:
            out += [(p.parent, f) for f in sorted(p.parent.glob("*.mcap"))]
        else:
            raise FileNotFoundError(f"{p}: not an episode .mcap, a folder of them or a catalog")
    return out


@dataclass(frozen=True)
class EpisodeCheck:
    """One episode to check (its catalog folder, file and catalog row): what an executor runs."""

    folder: Path
    path: Path
    row: dict | None
    detectors: tuple[str, ...] | None


@dataclass
class CheckOutcome:
    """An episode's result and frame times, or why it could not be read."""

    result: EpisodeResult | None
    t_ns: np.ndarray | None
    error: str = ""


def check_task(task: EpisodeCheck, report: Report) -> CheckOutcome:
    """What an executor runs per episode: every detector and feature on it."""
    try:
        view = EpisodeView.open(task.path, task.row)
        return CheckOutcome(check_episode(view, task.detectors), view.t_ns)
    except (EpisodeReadError, OSError, ValueError) as exc:
        return CheckOutcome(None, None, str(exc))


def detect(
    paths: list[Path],
    detectors: list[str] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    executor: ExecutorOptions | None = None,
) -> DetectReport:
    """Check the episodes in ``paths`` (each a task of ``executor``; default: here, one at a time)
    and upsert their flags into each catalog folder."""
    unknown = sorted(set(detectors or []) - set(DETECTOR_NAMES))
    if unknown:
        raise UserError(f"unknown detector(s) {unknown}; known: {', '.join(DETECTOR_NAMES)}")
    found = find_episodes(paths)
    if not found:
        raise UserError(f"no episode .mcap files in {', '.join(map(str, paths))}")
    rows = {
        folder: {r["path"]: r for r in catalog.read_rows(folder / catalog.EPISODES_FILE)}
        for folder in dict.fromkeys(folder for folder, _ in found)
    }
    names = tuple(detectors) if detectors else None
    tasks = (EpisodeCheck(f, p, rows[f].get(p.name), names) for f, p in found)
    report = DetectReport()
    by_dir: dict[Path, list[tuple[EpisodeResult, object]]] = {}
    with Executor(executor or ExecutorOptions()) as pool:
        # In the episodes' order, whichever finishes first: the report reads the same either way.
        for i, (task, out) in enumerate(pool.map(check_task, tasks, ordered=True)):
            if isinstance(out, TaskFailed):
                report.failed[str(task.path)] = out.reason
            elif out.result is None:
                report.failed[str(task.path)] = out.error
            else:
                by_dir.setdefault(task.folder, []).append((out.result, out.t_ns))
            if progress:
                progress("qc detect", i + 1, len(found))
    for folder, results in by_dir.items():
        _store(folder, results, detectors, report)
    return report


def _store(folder: Path, results, detectors, report: DetectReport) -> None:
    old = {r["episode_id"]: r for r in catalog.read_rows(folder / catalog.QC_EPISODES_FILE)}
    features = {eid: json.loads(r["features_json"]) for eid, r in old.items()}
    t_of = {}
    for res, t_ns in results:
        features[res.episode_id] = {**features.get(res.episode_id, {}), **res.features}
        res.features = features[res.episode_id]
        t_of[res.episode_id] = t_ns
    cat = catalog_flags(features)  # cheap, on stored features: always all of them
    new_ids = {res.episode_id for res, _ in results}
    # A catalog detector's verdict on an episode checked earlier can change (a copy of it arrived):
    # rewrite those rows too, from the stored episode flags plus the new catalog flags.
    old_flags = _stored_flags(folder / catalog.QC_FLAGS_FILE)
    flag_out: list[catalog.QcFlagRow] = []
    for res, t_ns in results:
        flags = res.flags + cat.get(res.episode_id, [])
        report.flags[res.episode_id] = flags
        report.checked.append(res.episode_id)
        flag_out += flag_rows(res.episode_id, flags, t_ns)
        if detectors:  # a partial run keeps the other detectors' flags of the episode
            flag_out += [
                r
                for r in old_flags
                if r.episode_id == res.episode_id
                and r.detector not in detectors
                and r.detector not in CATALOG_DETECTORS
            ]
    touched = set(new_ids)
    for eid in features:
        if eid in new_ids:
            continue
        kept = [r for r in old_flags if r.episode_id == eid and r.detector not in CATALOG_DETECTORS]
        now = flag_rows(eid, cat.get(eid, []))
        before = [r for r in old_flags if r.episode_id == eid and r.detector in CATALOG_DETECTORS]
        if [(r.detector, r.reason) for r in before] != [(r.detector, r.reason) for r in now]:
            flag_out += kept + now
            touched.add(eid)
    catalog.upsert(
        folder / catalog.QC_FLAGS_FILE, catalog.QC_FLAG_COLUMNS, "episode_id", flag_out, touched
    )
    ep_rows = [
        catalog.QcEpisodeRow(
            episode_id=res.episode_id,
            detectors=tuple(sorted(detectors or DETECTOR_NAMES)),
            n_flags=len(report.flags[res.episode_id]),
            features_json=json.dumps(res.features, sort_keys=True),
            qc_version=QC_VERSION,
        )
        for res, _ in results
    ]
    catalog.upsert(
        folder / catalog.QC_EPISODES_FILE, catalog.QC_EPISODE_COLUMNS, "episode_id", ep_rows, set()
    )


QC_VERSION = "1.0"
