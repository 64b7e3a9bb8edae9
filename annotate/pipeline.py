"""The stages over many episodes, each with its account: episodes in = labelled + skipped + failed.

Re-runs are idempotent: the same inputs, parameters and seed give the same sidecar bytes, and a
sidecar that already holds them is not rewritten. Records a person edited are never overwritten
silently: ``tasks`` skips an episode whose clips or steps a person edited, ``steps`` one whose steps
a person edited, ``augment`` keeps a person's variants; ``force`` overrides.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from annotate.augment import augment_doc
from annotate.backends import RuleLabeler
from annotate.propose import load_context, tasks_doc
from annotate.sidecar import episode_paths, human_edited, labels_target, write_labels
from schemas.episode_read import EpisodeReadError
from schemas.labels import LabelsDocument, Step, load_labels
from schemas.problems import ValidationError
from schemas.versioning import SchemaVersionError

__all__ = ["Account", "run_tasks", "run_steps", "run_augment", "label_folder"]

Progress = Callable[[str, int, int], None]


@dataclass
class Account:
    episodes_in: int = 0
    labelled: list[str] = field(default_factory=list)  # sidecars written or already current
    written: int = 0
    unchanged: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (episode, reason)
    failed: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    clips: int = 0
    steps: int = 0
    variants: int = 0

    def as_dict(self) -> dict:
        return {
            "episodes_in": self.episodes_in,
            "episodes_labelled": len(self.labelled),
            "sidecars_written": self.written,
            "sidecars_unchanged": self.unchanged,
            "clips": self.clips,
            "steps": self.steps,
            "variants": self.variants,
            "skipped": [{"episode": e, "reason": r} for e, r in self.skipped],
            "failed": [{"episode": e, "reason": r} for e, r in self.failed],
            "notes": list(self.notes),
            "labels": list(self.labelled),
        }


_USER_ERRORS = (EpisodeReadError, ValidationError, SchemaVersionError, OSError, ValueError)


def _count(acc: Account, doc: LabelsDocument, path: Path, written: bool) -> None:
    acc.labelled.append(str(path))
    acc.written += written
    acc.unchanged += not written
    acc.clips += len(doc.clips)
    acc.steps += len(doc.steps)
    acc.variants += sum(len(s.variants) for s in doc.steps)


def _existing(target: Path) -> LabelsDocument | None:
    return load_labels(target) if target.exists() else None


def _stage(paths, labels_dir, force, backend, do_steps, progress, acc: Account) -> Account:
    backend = backend or RuleLabeler()
    eps = episode_paths([Path(p) for p in paths])
    acc.episodes_in += len(eps)
    for i, ep in enumerate(eps):
        if progress:
            progress("steps" if do_steps else "tasks", i, len(eps))
        try:
            if not ep.is_file():
                raise OSError(f"{ep}: no such episode file")
            ctx = load_context(ep)
            target = labels_target(ep, labels_dir, ctx.episode.episode_id)
            old = _existing(target)
            if do_steps and old is not None:
                edited = human_edited(old, ("steps",))
                if edited and not force:
                    acc.skipped.append(
                        (
                            str(ep),
                            f"{target}: steps {', '.join(edited)} were edited by a person; "
                            "kept (use --force to relabel)",
                        )
                    )
                    continue
                base = old
            else:
                edited = human_edited(old, ("clips", "steps")) if old else []
                if edited and not force and not do_steps:
                    acc.skipped.append(
                        (
                            str(ep),
                            f"{target}: records {', '.join(edited)} were edited by a person; "
                            "kept (use --force to relabel)",
                        )
                    )
                    continue
                base = tasks_doc(ctx, target, backend.params)
                if not do_steps and old is not None and old.clips == base.clips:
                    base = replace(base, steps=old.steps)  # same clips: keep their steps
            doc = base
            if do_steps:
                doc, notes = backend.steps(ctx, base)
                acc.notes += notes
                if old is not None:
                    doc = _keep_variants(old, doc)
            _count(acc, doc, target, write_labels(target, doc))
        except _USER_ERRORS as exc:
            acc.failed.append((str(ep), str(exc)))
    if progress:
        progress("steps" if do_steps else "tasks", len(eps), len(eps))
    return acc


def _keep_variants(old: LabelsDocument, new: LabelsDocument) -> LabelsDocument:
    """Variants of a step whose range and fields did not change survive relabelling."""
    by_key = {_label_key(s): s.variants for s in old.steps}
    steps = tuple(replace(s, variants=by_key.get(_label_key(s), s.variants)) for s in new.steps)
    return replace(new, steps=steps)


def _label_key(s: Step) -> tuple[object, ...]:
    return (s.clip_id, s.frame_start, s.frame_end, s.hand, s.object, s.primitive, s.sentence)


def run_tasks(paths, labels_dir=None, force=False, backend=None, progress=None) -> Account:
    """Stage 1 for EPISODE files or folders of ``*.mcap``."""
    return _stage(paths, labels_dir, force, backend, False, progress, Account())


def run_steps(paths, labels_dir=None, force=False, backend=None, progress=None) -> Account:
    """Stage 2 on each episode's sidecar (running stage 1 first where there is none)."""
    return _stage(paths, labels_dir, force, backend, True, progress, Account())


def _sidecars(paths, labels_dir) -> list[tuple[str, Path]]:
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.labels.json"))
            if not found:
                out += [(str(ep), labels_target(ep, labels_dir)) for ep in sorted(p.glob("*.mcap"))]
            out += [(str(f), f) for f in found]
        elif p.name.endswith(".labels.json"):
            out.append((str(p), p))
        else:
            out.append((str(p), labels_target(p, labels_dir)))
    return out


def run_augment(
    paths, labels_dir=None, seed=0, force=False, progress=None, paraphraser=None
) -> Account:
    """Fill the variants of every step of the sidecars given (or of the episodes given); from the
    grammar, or from ``paraphraser`` (``annotate.paraphrase.LLMParaphraser``) where given."""
    acc = Account()
    items = _sidecars(paths, labels_dir)
    acc.episodes_in = len(items)
    for i, (name, target) in enumerate(items):
        if progress:
            progress("augment", i, len(items))
        try:
            if not target.exists():
                acc.skipped.append((name, f"{target}: no labels yet (run tasks and steps first)"))
                continue
            doc, _, kept = augment_doc(load_labels(target), seed, force, paraphraser)
            if kept:
                acc.notes.append(f"{target}: kept the variants a person edited on {kept} step(s)")
            _count(acc, doc, target, write_labels(target, doc))
        except _USER_ERRORS as exc:
            acc.failed.append((name, str(exc)))
    if progress:
        progress("augment", len(items), len(items))
    if paraphraser is not None:
        st = paraphraser.stats
        acc.notes += st.notes
        acc.notes.append(
            f"llm: {st.steps} steps, {st.from_model} variants from the model, "
            f"{st.from_grammar} from the grammar, {st.rejected} refused by the checks; "
            f"{st.requests} requests sent, {st.cached} replies from the cache"
        )
    return acc


def label_folder(
    episodes_dir, labels_dir, seed: int = 0, force: bool = False, backend=None, progress=None
) -> dict:
    """Tasks, steps and augment for every ``*.mcap`` of ``episodes_dir`` into ``labels_dir``.

    Returns the account: ``episodes_in``, ``episodes_labelled``, ``clips``, ``steps``,
    ``variants``, ``skipped`` / ``failed`` (each with the episode and the reason), ``notes``.
    """
    labels_dir = Path(labels_dir)
    eps = episode_paths([Path(episodes_dir)])
    acc = run_steps(eps, labels_dir, force, backend, progress)
    done = [Path(p) for p in acc.labelled]
    aug = run_augment(done, labels_dir, seed, force, progress)
    result = aug.as_dict()
    result.update(
        episodes_in=acc.episodes_in,
        skipped=[{"episode": e, "reason": r} for e, r in acc.skipped + aug.skipped],
        failed=[{"episode": e, "reason": r} for e, r in acc.failed + aug.failed],
        notes=acc.notes + aug.notes,
    )
    return result
