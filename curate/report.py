"""``umi qc report``: one self-contained HTML page for a catalog folder or a single episode.

Per episode: a timeline of tracking validity and gripper width per arm with the flagged spans
shaded, and JPEG thumbnails of the first frame of each flagged span; for a catalog also the
distributions of the catalog's QC columns and the summary. Plots are matplotlib PNGs and thumbnails
JPEGs, all embedded as base64 data URIs, so the file can be mailed or archived alone.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from curate.catalog_query import Catalog, load_catalog, summarize  # noqa: E402
from schemas import catalog  # noqa: E402
from schemas.atomic import write_text_atomic  # noqa: E402
from schemas.episode_read import iter_camera_frames, read_episode  # noqa: E402

MAX_THUMBS_PER_EPISODE = 6
THUMB_WIDTH = 240
DIST_COLUMNS = (
    "duration_s",
    "pose_valid_fraction",
    "gripper_valid_fraction",
    "max_pose_gap_ms",
    "jitter_mm",
    "tag_detection_rate",
    "blur_score_min",
)


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _jpeg(rgb: np.ndarray) -> str:
    h, w = rgb.shape[:2]
    small = cv2.resize(rgb, (THUMB_WIDTH, max(1, round(h * THUMB_WIDTH / w))), cv2.INTER_AREA)
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80]
    )
    return "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode()


def _timeline(ep, flags: list[dict]) -> str:
    sides = list(ep.arms)
    fig, axes = plt.subplots(len(sides), 1, figsize=(9, 1.8 * len(sides)), squeeze=False)
    t = (ep.t_ns - ep.t_ns[0]) / 1e9
    for ax, side in zip(axes[:, 0], sides, strict=True):
        arm = ep.arms[side]
        ax.plot(t, arm.width_m * 1000, lw=1, label="width (mm)")
        ax.fill_between(
            t,
            0,
            95,
            where=~arm.pose_valid,
            color="red",
            alpha=0.3,
            step="mid",
            label="pose invalid",
        )
        for f in flags:
            s, e = f["frame_start"], min(f["frame_end"], len(t)) - 1
            if 0 <= s <= e:
                ax.axvspan(t[s], t[e] + 1 / 30, color="orange", alpha=0.25)
        ax.set_ylim(0, 95)
        ax.set_ylabel(f"{side}\nwidth mm")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time (s); orange: flagged spans")
    return _png(fig)


def _thumbs(ep, flags: list[dict]) -> list[tuple[str, str]]:
    wanted: dict[str, dict[int, str]] = {}
    for f in flags[:MAX_THUMBS_PER_EPISODE]:
        side = next(
            (s for s in ep.cameras if f["reason"].startswith(s)), next(iter(ep.cameras), None)
        )
        if side is None:
            continue
        k = min(max(int(f["frame_start"]), 0), ep.n_frames - 1)
        wanted.setdefault(side, {})[k] = f"{f['detector']}: frame {k} ({side})"
    out = []
    for side, frames in wanted.items():
        for k, img in iter_camera_frames(ep.path, side, ep.t_ns, frames=frames.keys()):
            out.append((frames[k], _jpeg(img)))
    return out


def _distributions(rows: list[dict]) -> str:
    cols = [c for c in DIST_COLUMNS if any(r.get(c) is not None for r in rows)]
    fig, axes = plt.subplots(1, len(cols), figsize=(2.4 * len(cols), 2.2), squeeze=False)
    for ax, c in zip(axes[0], cols, strict=True):
        ax.hist([r[c] for r in rows if r.get(c) is not None], bins=20)
        ax.set_title(c, fontsize=8)
        ax.tick_params(labelsize=7)
    return _png(fig)


CSS = (
    "body{font-family:sans-serif;margin:2em;max-width:70em}table{border-collapse:collapse}"
    "td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}.error{color:#b00}"
    ".warning{color:#a60}figure{display:inline-block;margin:4px}figcaption{font-size:75%}"
)


def _episode_section(path: Path, flags: list[dict], row: dict | None) -> str:
    ep = read_episode(path)
    e = html.escape
    parts = [f"<h2 id='{e(ep.episode_id)}'>{e(ep.episode_id)}</h2>"]
    if row:
        parts.append(
            f"<p>{e(str(row.get('task_id')))} ({e(str(row.get('task_family')))}), "
            f"{row.get('duration_s', 0):.1f} s, {row.get('frames')} frames</p>"
        )
    parts.append(f"<img src='{_timeline(ep, flags)}' alt='timeline'>")
    if flags:
        parts.append(
            "<table><tr><th>detector</th><th>severity</th><th>frames</th><th>reason</th></tr>"
        )
        for f in flags:
            parts.append(
                f"<tr class='{e(f['severity'])}'><td>{e(f['detector'])}</td><td>{e(f['severity'])}"
                f"</td><td>{f['frame_start']}..{f['frame_end'] - 1}</td><td>{e(f['reason'])}</td></tr>"
            )
        parts.append("</table>")
        for caption, uri in _thumbs(ep, flags):
            parts.append(f"<figure><img src='{uri}'><figcaption>{e(caption)}</figcaption></figure>")
    else:
        parts.append("<p>No QC flags.</p>")
    return "\n".join(parts)


def render_report(path: str | Path) -> str:
    """HTML for a catalog folder (or its episodes.parquet) or one episode .mcap."""
    path = Path(path)
    e = html.escape
    if path.suffix == ".mcap":
        folder = path.parent
        flags = [f for f in catalog.read_rows(folder / catalog.QC_FLAGS_FILE)]
        rows = {r["path"]: r for r in catalog.read_rows(folder / catalog.EPISODES_FILE)}
        row = rows.get(path.name)
        eid = row["episode_id"] if row else read_episode(path).episode_id
        body = _episode_section(path, [f for f in flags if f["episode_id"] == eid], row)
        title = f"QC report: {eid}"
    else:
        cat: Catalog = load_catalog(path)
        s = summarize(cat)
        body_parts = [
            f"<p>{s['episodes']} episodes from {s['sessions']} sessions, {s['hours']:.3f} h; "
            f"{s['raw_used_fraction']:.0%} of raw frames used; {s['episodes_flagged']} episodes "
            f"flagged.</p>",
            "<table><tr><th>what</th><th>value</th></tr>",
        ]
        for key in (
            "hours_by_task_family",
            "hours_by_site",
            "drop_reasons_frames",
            "quarantined_sessions",
            "qc_flags_by_detector",
        ):
            body_parts.append(f"<tr><td>{key}</td><td>{e(str(s[key]))}</td></tr>")
        body_parts.append("</table>")
        if cat.episodes:
            body_parts.append(f"<h2>Distributions</h2><img src='{_distributions(cat.episodes)}'>")
        for row in cat.episodes:
            body_parts.append(
                _episode_section(cat.root / row["path"], cat.flags_of(row["episode_id"]), row)
            )
        body = "\n".join(body_parts)
        title = f"QC report: {cat.root.name}"
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{e(title)}</h1>\n{body}\n</body></html>\n"
    )


def write_report(path: str | Path, out: str | Path) -> Path:
    out = Path(out)
    write_text_atomic(out, render_report(path))
    return out
