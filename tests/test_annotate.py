"""annotate: rule-based labels against the simulator's truth, re-runs, human review, augment, dedup,
and the VLM backend against a local HTTP server."""

from __future__ import annotations

import importlib.util
import itertools
import json
import threading
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest
from typer.testing import CliRunner

from annotate.augment import generate_variants
from annotate.backends import VLMLabeler
from annotate.cli import app
from annotate.dedup import dedup, read_instructions
from annotate.pipeline import label_folder, run_steps
from annotate.review import export_review, import_review
from annotate.textsim import near_duplicate, normalize, similarity
from schemas.labels import Variants, load_labels, save_labels
from schemas.problems import ValidationError

ROOT = Path(__file__).resolve().parents[1]
LIBERO = ROOT.parent / "shared" / "fixtures" / "instructions" / "libero_task_instructions.tsv"


def _metrics():
    spec = importlib.util.spec_from_file_location(
        "annotate_metrics", ROOT / "benchmarks" / "annotate_metrics.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def labelled(sim_episodes, tmp_path_factory):
    _, episodes = sim_episodes
    labels = tmp_path_factory.mktemp("annotate") / "labels"
    account = label_folder(episodes, labels, seed=0)
    return episodes, labels, account


def test_rule_labels_match_ground_truth(sim_episodes, labelled):
    session, _ = sim_episodes
    episodes, labels, account = labelled
    m = _metrics()
    truth = m.load_truth(session)
    scorer = m.Scorer(tol=5)
    from schemas.episode_read import read_episode

    for mcap in sorted(episodes.glob("*.mcap")):
        ep = read_episode(mcap)
        doc = load_labels(labels / f"{ep.episode_id}.labels.json")
        assert doc.source.episode_file == str(Path("..") / "episodes" / mcap.name) or (
            (labels / doc.source.episode_file).resolve() == mcap.resolve()
        )
        scorer.add(truth, ep.t_ns, doc)
    r = scorer.result()
    assert r["clip_iou"] >= 0.85, r
    assert r["boundary_f1"] >= 0.85, r
    assert r["primitive_acc"] >= 0.85, r
    assert r["hand_acc"] >= 0.85, r
    assert account["episodes_in"] == len(list(episodes.glob("*.mcap")))
    assert account["episodes_labelled"] == account["episodes_in"]
    assert account["skipped"] == [] and account["failed"] == []
    assert account["variants"] >= 19 * account["steps"] > 0
    # Objects come from the session.json attached to each episode.
    objects = {s.object for f in labels.glob("*.labels.json") for s in load_labels(f).steps}
    assert objects <= {"yellow sponge", "red cup"} and "yellow sponge" in objects


def test_rerun_is_idempotent_and_keeps_human_edits(labelled, tmp_path):
    episodes, labels, _ = labelled
    work = tmp_path / "labels"
    work.mkdir()
    for f in labels.glob("*.labels.json"):
        (work / f.name).write_bytes(f.read_bytes())
    before = {f.name: f.read_bytes() for f in work.glob("*.labels.json")}
    again = label_folder(episodes, work, seed=0)
    assert {f.name: f.read_bytes() for f in work.glob("*.labels.json")} == before
    assert again["sidecars_written"] == 0
    # A person's edit is kept (and reported) unless forced.
    target = sorted(work.glob("*.labels.json"))[-1]
    doc = load_labels(target)
    first = doc.steps[0]
    first = replace(
        first, primitive="other", provenance=replace(first.provenance, edited_fields=("primitive",))
    )
    save_labels(target, replace(doc, steps=(first, *doc.steps[1:])))
    edited = target.read_bytes()
    mcap = episodes / target.name.replace(".labels.json", ".mcap")
    acc = run_steps([mcap], work)
    assert target.read_bytes() == edited
    assert len(acc.skipped) == 1 and "edited by a person" in acc.skipped[0][1]
    acc = run_steps([mcap], work, force=True)
    assert acc.skipped == [] and load_labels(target).steps[0].primitive != "other"


def test_review_round_trip_records_edited_fields(labelled, tmp_path):
    episodes, labels, _ = labelled
    target = tmp_path / "x.labels.json"
    src = max(labels.glob("*.labels.json"), key=lambda f: len(load_labels(f).steps))
    target.write_bytes(src.read_bytes())
    mcap = episodes / src.name.replace(".labels.json", ".mcap")
    review = export_review(mcap, target, tmp_path / "review")
    thumbs = sorted(
        (tmp_path / "review" / f"{load_labels(target).episode_id}.review").glob("*.jpg")
    )
    assert thumbs and thumbs[0].read_bytes()[:2] == b"\xff\xd8"
    lines = review.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("step | s1 |"))
    cols = [c.strip() for c in lines[i].split("|")]
    cols[5] = "move" if cols[5] != "move" else "lift"
    lines[i] = " | ".join(cols)
    review.write_text("\n".join(lines) + "\n")
    _, doc, n = import_review(review, reviewer="rev-7")
    step = next(s for s in doc.steps if s.step_id == "s1")
    assert n == 1
    assert step.provenance.edited_fields == ("primitive",)
    assert step.provenance.reviewer == "rev-7"
    assert step.sentence.startswith(("Move", "Pick up"))
    assert step.variants == Variants()
    untouched = next(s for s in doc.steps if s.step_id == "s0")
    assert untouched.provenance.edited_fields == ()
    assert load_labels(target) == doc

    # Strict checks: each error names the file, the line and the field.
    j = next(k for k, line in enumerate(lines) if line.startswith("step | s2 |"))
    n_frames = load_labels(target).frame_count
    cases = {
        "primitive": lambda c: c.__setitem__(5, "juggle"),
        "hand": lambda c: c.__setitem__(6, "third"),
        "sentence": lambda c: c.__setitem__(8, "  "),
        "frame_end": lambda c: c.__setitem__(4, str(n_frames + 5)),
    }
    for field, edit in cases.items():
        bad = list(lines)
        cols = [c.strip() for c in bad[j].split("|")]
        edit(cols)
        bad[j] = " | ".join(cols)
        review.write_text("\n".join(bad) + "\n")
        with pytest.raises(ValidationError) as err:
            import_review(review)
        msg = str(err.value)
        assert f"{review}: line {j + 1}, field '{field}'" in msg, msg
    # Overlap and gap: move s2's start back into s1, or forward leaving frames unlabelled.
    for delta, word in ((-3, "overlaps"), (3, "gap")):
        bad = list(lines)
        cols = [c.strip() for c in bad[j].split("|")]
        cols[3] = str(int(cols[3]) + delta)
        bad[j] = " | ".join(cols)
        review.write_text("\n".join(bad) + "\n")
        with pytest.raises(ValidationError) as err:
            import_review(review)
        assert word in str(err.value) and f"line {j + 1}, field 'frame_start'" in str(err.value)
    assert load_labels(target) == doc  # nothing written by a refused import


def test_augment_variants_distinct_and_faithful():
    v = generate_variants("lift", "red cup", "right", seed=3)
    assert v == generate_variants("lift", "red cup", "right", seed=3)
    assert v != generate_variants("lift", "red cup", "right", seed=4)
    assert len(v["rewrites"]) >= 16 and len(v["simplified"]) >= 3
    every = [*v["rewrites"], *v["simplified"], "Pick up the red cup using the right hand."]
    assert len({normalize(t) for t in every}) == len(every)
    assert not any(near_duplicate(a, b) for a, b in itertools.combinations(every, 2))
    verbs = ("pick", "lift", "raise")
    for t in v["rewrites"]:
        low = t.lower()
        assert "red cup" in low and "right" in low and any(w in low for w in verbs), t
    for t in v["simplified"]:
        assert "cup" in t.lower() and any(w in t.lower() for w in verbs), t
    assert any("right" not in t.lower() for t in v["simplified"])
    assert any("red" not in t.lower() for t in v["simplified"])
    for prim in ("wipe", "press", "fold", "other"):
        for hand in ("left", "both"):
            w = generate_variants(prim, "unknown", hand)
            assert len(w["rewrites"]) + len(w["simplified"]) >= 19


def test_similarity_definitions():
    assert normalize("Pick up THE red cup!") == "pick up red cup"
    assert near_duplicate("Pick up the red cup now.", "Pick up the red cup.")
    assert not near_duplicate(
        "pick up the book and place it in the left compartment of the caddy",
        "pick up the book and place it in the right compartment of the caddy",
    )
    assert (
        similarity("With the right hand, pick up the cup", "Pick up the cup with the right hand")
        < 0.6
    )


def test_dedup_libero_fixture(tmp_path):
    if not LIBERO.exists():
        pytest.skip(f"fixtures folder absent: {LIBERO} (shared/fixtures is not part of a clone)")
    items = read_instructions(LIBERO)
    assert len(items) == 130
    result = dedup([], items, threshold=1.0)
    exact = [r for r in result.removed if r.reason == "exact_test"]
    assert len(exact) == 18
    assert sum(r.item.text == r.match.text for r in exact) == 17  # and one differs only in case
    # Train on libero_90, evaluate the other suites, through the CLI.
    lines = LIBERO.read_text().splitlines()
    train, test = tmp_path / "train.tsv", tmp_path / "test.tsv"
    train.write_text("\n".join([lines[0], *[x for x in lines[1:] if x.startswith("libero_90")]]))
    test.write_text("\n".join([lines[0], *[x for x in lines[1:] if not x.startswith("libero_90")]]))
    out = tmp_path / "report.json"
    res = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"}).invoke(
        app, ["dedup", "--train", str(train), "--test", str(test), "-o", str(out)]
    )
    assert res.exit_code == 0, res.output
    report = json.loads(out.read_text())
    assert report["test_in"] == 40
    removed = {r["text"]: r for r in report["removals"]}
    assert "pick up the book and place it in the back compartment of the caddy" in removed
    assert any(r["reason"] == "exact_train" and not r["identical_text"] for r in removed.values())
    assert all(
        r["reason"]
        in (
            "exact_train",
            "lexical_train",
            "semantic_train",
            "exact_test",
            "lexical_test",
            "semantic_test",
        )
        for r in removed.values()
    )
    assert report["kept"] + report["removed"] == 40


class _Server:
    """An OpenAI-compatible chat-completions endpoint on 127.0.0.1 answering a fixed content."""

    def __init__(self, content_for):
        self.requests: list[dict] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append(
                    {"path": self.path, "auth": self.headers.get("Authorization"), "body": body}
                )
                content = content_for(body)
                data = json.dumps(
                    {"choices": [{"message": {"role": "assistant", "content": content}}]}
                ).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.httpd = HTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_vlm_backend_good_and_malformed_replies(labelled, tmp_path):
    episodes, labels, _ = labelled
    mcap = sorted(episodes.glob("*.mcap"))[-1]

    def good(body):
        proposal = json.loads(body["messages"][1]["content"][0]["text"])
        steps = [dict(s, object="blue cloth") for s in proposal["proposed_steps"]]
        for s in steps:
            s.pop("sentence")
        return "```json\n" + json.dumps({"steps": steps}) + "\n```"

    with _Server(good) as srv:
        lab = VLMLabeler(base_url=srv.url, model="test-vlm", api_key="k123")
        acc = run_steps([mcap], tmp_path / "good", backend=lab)
    assert acc.failed == [] and acc.notes == []
    req = srv.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer k123"
    images = [p for p in req["body"]["messages"][1]["content"] if p["type"] == "image_url"]
    assert images and images[0]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    doc = load_labels(tmp_path / "good" / f"{mcap.stem}.labels.json")
    assert all(s.object == "blue cloth" for s in doc.steps)
    assert all(s.provenance.labeler == "vlm:test-vlm" for s in doc.steps)
    assert all("blue cloth" in s.sentence for s in doc.steps)

    def malformed(body):
        return json.dumps(
            {
                "steps": [
                    {
                        "clip_id": "c0",
                        "frame_start": 0,
                        "frame_end": 10**6,
                        "hand": "tail",
                        "object": "x",
                        "primitive": "dance",
                    }
                ]
            }
        )

    with _Server(malformed) as srv:
        lab = VLMLabeler(base_url=srv.url, model="test-vlm")
        acc = run_steps([mcap], tmp_path / "bad", backend=lab)
    assert len(acc.notes) == 1 and "rejected" in acc.notes[0] and "hand" in acc.notes[0]
    kept = load_labels(tmp_path / "bad" / f"{mcap.stem}.labels.json")
    assert kept.steps and all(s.provenance.labeler.startswith("heuristic") for s in kept.steps)


def test_cli_usage_errors(tmp_path):
    runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
    res = runner.invoke(app, ["tasks", str(tmp_path / "missing.mcap")])
    assert res.exit_code == 2 and "not found" in res.output
    res = runner.invoke(app, ["steps", str(tmp_path), "--backend", "vlm"])
    assert res.exit_code == 2
    bad = tmp_path / "r.review.txt"
    bad.write_text("clip | c0 | 0 | 10 | A | x\n")
    res = runner.invoke(app, ["import", str(bad)])
    assert res.exit_code == 2 and "header" in res.output
    for cmd in ("tasks", "steps", "export", "import", "augment", "dedup"):
        assert runner.invoke(app, [cmd, "--help"]).exit_code == 0


# ---- the `human` realism level: annotation that holds on a person's motion (issue 16) ----


@pytest.fixture(scope="module")
def human_labelled(tmp_path_factory):
    """A short `human`-level session (co-articulated, paused and corrected moves, re-grasps,
    drifting and helping idle hands, START/STOP away from the task, several clips per episode),
    simulated, ingested and labelled through the real pipeline."""
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    root = tmp_path_factory.mktemp("human")
    config = SimConfig(seed=15, minutes=0.5, task_id="F010", realism="human", resolution=(240, 180))
    session = simulate(root / "session", config).session_dir
    episodes = root / "episodes"
    ingest_many([session], episodes, IngestOptions())
    labels = root / "labels"
    account = run_steps([episodes], labels)
    return session, episodes, labels, account


def test_rule_labels_hold_on_human_motion(human_labelled):
    from annotate.signals import compute_signals
    from schemas.episode_read import read_episode

    session, episodes, labels, account = human_labelled
    assert account.failed == [] and account.skipped == []
    m = _metrics()
    truth = m.load_truth(session)
    ours = m.Scorer(tol=5)
    base = {k: m.Scorer(tol=5) for k in m.BASELINES}
    eps = [read_episode(p) for p in sorted(episodes.glob("*.mcap"))]
    common = m.most_common_primitive([(truth, ep.t_ns) for ep in eps])
    several = 0
    for ep in eps:
        doc = load_labels(labels / f"{ep.episode_id}.labels.json")
        ours.add(truth, ep.t_ns, doc)
        for k, d in m.baseline_docs(compute_signals(ep), common).items():
            base[k].add(truth, ep.t_ns, d)
        n_truth = len(m.truth_ranges(truth, ep.t_ns)[0])
        several += n_truth > 1 and len(doc.clips) == n_truth
    r = ours.result()
    # The benchmark's targets at this level (0.85, 0.8, 0.85, 0.85 over its ten sessions) less
    # 0.05 for one short session, and each at least 0.1 above its trivial baseline.
    targets = {"clip_iou": 0.8, "boundary_f1": 0.75, "primitive_acc": 0.8, "hand_acc": 0.8}
    for k, target in targets.items():
        b = base[k].result()[k]
        assert r[k] >= target and r[k] >= b + 0.1, (k, r[k], b, r)
    # Episodes holding several tasks get as many clips, found from the motion alone.
    assert several >= 1
