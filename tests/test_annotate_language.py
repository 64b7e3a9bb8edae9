"""annotate language: the packaged embedding model offline, the object/action check, semantic
de-duplication on the labelled paraphrase set and through the CLI, and the LLM paraphraser against
a real chat-completions server on 127.0.0.1 (good, malformed, off-meaning and slow replies)."""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from typer.testing import CliRunner

from annotate import embed
from annotate.agreement import Sense, agree
from annotate.cli import app
from annotate.frames import frame
from annotate.paraphrase import LLMParaphraser, check_variants
from annotate.senses import EmbeddingSense
from annotate.textsim import (
    SEMANTIC_THRESHOLD,
    LexicalMatcher,
    SemanticMatcher,
    get_matcher,
    near_duplicate,
    normalize,
)

ROOT = Path(__file__).resolve().parents[1]
LIBERO = ROOT.parent / "shared" / "fixtures" / "instructions" / "libero_task_instructions.tsv"
RUNNER = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})


def _metrics() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "annotate_metrics", ROOT / "benchmarks" / "annotate_metrics.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def embedder() -> embed.Embedder:
    if not embed.available():
        pytest.skip(f"the embedding model is not installed (pip install '{embed.EXTRA}')")
    old = {k: os.environ.get(k) for k in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")}
    os.environ.update(HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    try:
        return embed.load_embedder()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def test_embedder_loads_offline_and_encodes(embedder: embed.Embedder) -> None:
    texts = ["open the drawer", "pull the drawer open", "close the drawer", "a man eats food"]
    v = embedder.encode(texts)
    assert v.shape == (4, 384) and v.dtype.name == "float32"
    assert abs(float((v * v).sum(1).max()) - 1.0) < 1e-5
    sims = v @ v.T
    assert sims[0, 1] > sims[0, 3] + 0.3  # paraphrase far closer than an unrelated sentence
    assert sims[0, 2] > 0.85  # and "close" is as close: the reason for the object/action check
    again = embed.Embedder(embedder.folder, check_hash=False).encode(texts[:1])
    assert float(abs(again - v[:1]).max()) < 1e-5  # batch of one = batch of four


def test_missing_model_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(embed, "MODEL_PACKAGE", "no_such_model_package_here")
    embed.load_embedder.cache_clear()
    try:
        with pytest.raises(embed.SemanticUnavailable, match=r"umi-pipeline\[semantic\]"):
            get_matcher("semantic")
        matcher, notice = get_matcher("auto")
        assert isinstance(matcher, LexicalMatcher)
        assert notice is not None and "umi-pipeline[semantic]" in notice
    finally:
        embed.load_embedder.cache_clear()


def _assert_agreement(
    same: list[tuple[str, str]], different: list[tuple[str, str]], sense: Sense | None = None
) -> None:
    """Each ``same`` pair may be one instruction; each ``different`` pair not, with a reason."""
    for a, b in same:
        assert agree(frame(a), frame(b), sense)[0], (a, b)
    for a, b in different:
        ok, why = agree(frame(a), frame(b), sense)
        assert not ok and why, (a, b)


def test_frames_keep_actions_objects_and_hands_apart() -> None:
    same = [
        ("take the red block from the drawer", "grasp the red block from the drawer"),
        ("press the button", "push the button"),
        ("go close the drawer", "close the drawer"),
        ("turn on the stove", "switch the stove on"),
        ("open the top drawer of the cabinet", "open the cabinet's top drawer"),
        ("Pick up the red cup using the right hand.", "With the right gripper, raise the red mug."),
    ]
    different = [
        ("open the drawer", "close the drawer"),
        ("turn on the stove", "turn off the stove"),
        ("put the red block on the plate", "put the blue block on the plate"),
        ("pick up the cup", "put down the cup"),
        ("stack the left bowl on the right bowl", "stack the right bowl on the left bowl"),
        ("put the frying pan on the cabinet shelf", "put the frying pan under the cabinet shelf"),
        ("put the bowl on the plate", "put the bowl on the stove"),
        ("Lift the cup using the left hand.", "Lift the cup using the right hand."),
        ("put the black bowl in the drawer", "put the black bowl in the drawer and close it"),
    ]
    _assert_agreement(same, different)


def test_frames_read_objects_as_meant() -> None:
    """Per object: its verb, its attributes and its place; possessives, "one", "and", terse forms."""
    same = [
        ("open the cabinet's top drawer", "open the top drawer of the cabinet"),
        ("close the bottom drawer, then pull open the top one", "shut the bottom drawer, open the top one"),
        ("put the butter and the soup in the basket", "put the soup and the butter in the basket"),
        ("stack the bowl on the right onto the one on the left", "stack the right bowl on the left bowl"),
        ("put the jam in the top drawer and close the drawer", "put the jam in the top drawer, shut it"),
        ("place the frontmost black bowl on the plate", "put the front black bowl on the plate"),
        ("bowl on stove", "put the bowl on the stove"),
        ("go ahead and shut the drawer for me", "close the drawer"),
        ("set both of the moka pots on the stove", "put the two moka pots on the stove"),
    ]  # fmt: skip
    different = [
        ("close the bottom drawer, open the top drawer", "open the bottom drawer, close the top drawer"),
        ("put the black bowl in the cabinet", "put the black bowl on top of the cabinet"),
        ("put the red mug on the right plate", "put the red mug to the right of the plate"),
        ("put the cup in front of the red and white cup", "put the red and white cup in front of the cup"),
        ("set both of the moka pots on the stove", "put the moka pot on the stove"),
        ("put the right-hand moka pot on the stove", "put the moka pot on the stove"),
        ("turn on the stove and put the moka pot next to it", "turn on the stove and put the moka pot on it"),
        ("place the book on top of the shelf", "place the book on the shelf"),
        ("open the lowest drawer", "open the drawer"),
    ]  # fmt: skip
    _assert_agreement(same, different)
    assert frame("put the right-hand moka pot on the stove").hand is None
    assert frame("grab the red cup with the right hand").hand == "right"


def test_sense_places_words_outside_the_tables(embedder: embed.Embedder) -> None:
    """Verbs and nouns no table lists, compared by the model, with the opposites guard."""
    sense = EmbeddingSense(embedder)
    same = [
        ("flick the switch", "press the switch"),
        ("fire up the stove", "turn on the stove"),
        ("grab the milk and toss it into the basket", "pick up the milk and put it in the basket"),
        ("yank the cup out of the drawer", "take the cup from the drawer"),
        ("pull the red block out of the drawer", "take the red block out of the drawer"),
        ("open the microwave oven", "open the microwave"),
        ("put the milk in the fridge", "put the milk in the refrigerator"),
    ]
    for a, b in same:
        assert not agree(frame(a), frame(b))[0], (a, b)  # the tables alone do not know them
    different = [
        ("fire up the stove", "turn off the stove"),
        ("kill the stove", "turn on the stove"),  # leans to "turn on" by 0.012: under the margin
        ("unfold the towel", "fold the towel"),
        ("unplug the kettle", "plug in the kettle"),
        ("yank the cup out of the drawer", "put the cup in the drawer"),
        ("hit the button", "release the button"),
        ("put the frying pan on the cabinet shelf", "put the frying pan on top of the cabinet"),
        ("put the cup in the drawer", "put the cup in the cabinet"),
        ("put the red mug on the plate", "put the red bowl on the plate"),
        ("put the red mug on the plate", "put the blue mug on the plate"),
    ]
    _assert_agreement(same, different, sense)
    # a place after its object is read by the tables: "on the stove top" is "on top of the stove"
    assert agree(
        frame("place the moka pot onto the stove top"), frame("put the moka pot on the stove")
    )[0]
    # a particle decides without the model: "shut off" is "turn off", never "turn on"
    assert agree(frame("shut off the stove"), frame("turn the stove off"))[0]
    assert not agree(frame("shut off the stove"), frame("switch on the stove"), sense)[0]


def test_labelled_set_meets_targets(embedder: embed.Embedder) -> None:
    if not LIBERO.exists():
        pytest.skip(f"fixtures folder absent: {LIBERO} (shared/fixtures is not part of a clone)")
    m = _metrics()
    groups = m.load_groups(LIBERO)
    assert len(groups) > 250 and len({g for g, _ in groups}) > 100
    r = m.pair_scores(SemanticMatcher(embedder), groups)
    assert r["precision"] >= 0.95 and r["recall"] >= 0.9, (r["misses"], r["merges"])
    assert r["merges_across_tasks"] == 0, r["merges"]


def test_dedup_cli_semantic_report_and_explain(embedder: embed.Embedder, tmp_path: Path) -> None:
    train, test = tmp_path / "train.txt", tmp_path / "test.txt"
    train.write_text("take the red block from the drawer\nopen the drawer\npress the red button\n")
    test.write_text(
        "grasp the red block from the drawer\n"  # semantic
        "close the drawer\n"  # opposite action: kept
        "take the blue block from the drawer\n"  # other object: kept
        "press the red button now\n"  # lexical
        "Open the drawer.\n"  # exact
    )
    out = tmp_path / "r.json"
    args = ["dedup", "--train", str(train), "--test", str(test), "-o", str(out)]
    res = RUNNER.invoke(app, [*args, "--method", "semantic", "--explain"])
    assert res.exit_code == 0, res.output
    rep = json.loads(out.read_text())
    assert rep["method"] == "semantic" and rep["threshold"] == SEMANTIC_THRESHOLD
    reasons = {r["text"]: (r["reason"], r["matched_text"]) for r in rep["removals"]}
    assert reasons == {
        "grasp the red block from the drawer": (
            "semantic_train",
            "take the red block from the drawer",
        ),
        "press the red button now": ("lexical_train", "press the red button"),
        "Open the drawer.": ("exact_train", "open the drawer"),
    }
    assert all(0 < r["score"] <= 1 for r in rep["removals"])
    misses = {m["text"]: m for m in rep["near_misses"]}
    assert "actions differ" in misses["close the drawer"]["why_not"]
    assert "near miss" in res.output and "semantic_train" in res.output
    res = RUNNER.invoke(app, [*args, "--method", "lexical"])
    assert res.exit_code == 0 and json.loads(out.read_text())["removed"] == 2
    assert RUNNER.invoke(app, [*args, "--method", "magic"]).exit_code == 2


# ---- the LLM paraphraser ----

SENTENCE = "Pick up the red cup using the right hand."
STEP: dict[str, Any] = {
    "step_id": "s0",
    "primitive": "lift",
    "object": "red cup",
    "hand": "right",
    "sentence": SENTENCE,
}
GOOD_REWRITES = [
    "Lift the red cup with the right hand.",
    "With the right gripper, raise the red cup.",
    "Use the right hand to grab the red mug.",
    "Have the right arm pick the red cup up.",
]
GOOD_SIMPLIFIED = ["Pick up the cup.", "Raise the red cup."]


class _Server:
    """A chat-completions endpoint on 127.0.0.1: ``reply(body)`` gives (content, delay_s)."""

    def __init__(self, reply: Callable[[dict[str, Any]], tuple[str, float]]) -> None:
        self.requests: list[dict[str, Any]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append(body)
                content, delay = reply(body)
                time.sleep(delay)
                data = json.dumps({"choices": [{"message": {"content": content}}]}).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except OSError:
                    pass  # the client gave up waiting

            def log_message(self, *args: Any) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> _Server:
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server() -> Iterator[Callable[..., _Server]]:
    started: list[_Server] = []

    def start(reply: Callable[[dict[str, Any]], tuple[str, float]]) -> _Server:
        s = _Server(reply).__enter__()
        started.append(s)
        return s

    yield start
    for s in started:
        s.__exit__()


def _para(url: str, cache: Path | None, **kw: Any) -> LLMParaphraser:
    return LLMParaphraser(
        url, "test-llm", "k1", cache_dir=cache, n_rewrites=4, n_simplified=2, **kw
    )


def _all_distinct(v: dict[str, list[str]]) -> bool:
    every = [*v["rewrites"], *v["simplified"], SENTENCE]
    return len({normalize(t) for t in every}) == len(every) and not any(
        near_duplicate(a, b) for a, b in itertools.combinations(every, 2)
    )


def test_llm_good_reply_is_used_and_cached(server: Callable[..., _Server], tmp_path: Path) -> None:
    reply = json.dumps({"rewrites": GOOD_REWRITES, "simplified": GOOD_SIMPLIFIED})
    srv = server(lambda body: (reply, 0.0))
    p = _para(srv.url, tmp_path / "cache")
    v = p.variants(STEP)
    assert v == {"rewrites": GOOD_REWRITES, "simplified": GOOD_SIMPLIFIED}
    assert p.stats.from_model == 6 and p.stats.from_grammar == 0 and p.stats.requests == 1
    body = srv.requests[0]
    assert body["model"] == "test-llm" and body["response_format"] == {"type": "json_object"}
    asked = json.loads(body["messages"][1]["content"])
    assert asked["instruction"] == SENTENCE and asked["hand"] == "right"
    assert "4 paraphrases" in body["messages"][0]["content"]
    cached = list((tmp_path / "cache").glob("*.json"))
    assert len(cached) == 1 and json.loads(cached[0].read_text())["content"] == reply
    again = _para(srv.url, tmp_path / "cache")
    assert again.variants(STEP) == v
    assert again.stats.requests == 0 and again.stats.cached == 1 and len(srv.requests) == 1


def test_llm_bad_variants_refused_then_filled(
    server: Callable[..., _Server], tmp_path: Path
) -> None:
    bad = {
        "rewrites": [
            GOOD_REWRITES[0],
            "Put down the red cup with the right hand.",  # other action
            "Lift the blue cup with the right hand.",  # other object
            "Lift the red cup with the left hand.",  # other hand
            "Lift the red cup with the right hand now.",  # near duplicate of the first
            SENTENCE,  # the sentence itself
            42,
        ],
        "simplified": ["Pick up the cup.", "Pick up the plate."],
    }
    srv = server(lambda body: (json.dumps(bad), 0.0))
    p = _para(srv.url, tmp_path / "c", retries=1)
    v = p.variants(STEP)
    assert v["rewrites"][0] == GOOD_REWRITES[0] and v["simplified"][0] == "Pick up the cup."
    assert len(v["rewrites"]) == 4 and len(v["simplified"]) == 2 and _all_distinct(v)
    assert p.stats.from_model == 2 and p.stats.from_grammar == 4 and p.stats.rejected >= 14
    assert len(srv.requests) == 2  # asked again, with the reasons
    problems = json.loads(srv.requests[1]["messages"][1]["content"])["previous_reply_problems"]
    assert any("action changed" in x for x in problems)
    assert any("object changed" in x for x in problems)
    assert any("hand changed" in x for x in problems)
    assert any("duplicates" in x for x in problems)
    ok, why = check_variants(SENTENCE, "not a list", "rewrites", [])
    assert ok == [] and why == ["rewrites is not a list"]


def test_llm_malformed_and_slow_replies_fall_back_to_grammar(
    server: Callable[..., _Server], tmp_path: Path
) -> None:
    srv = server(lambda body: ("here are some paraphrases: lift it", 0.0))
    p = _para(srv.url, tmp_path / "c1", retries=1)
    v = p.variants(STEP)
    assert len(srv.requests) == 2 and p.stats.from_model == 0 and p.stats.from_grammar == 6
    assert _all_distinct(v) and any("not JSON" in n for n in p.stats.notes)
    slow = server(lambda body: (json.dumps({"rewrites": GOOD_REWRITES}), 2.0))
    p = _para(slow.url, tmp_path / "c2", retries=0, timeout_s=0.3)
    v = p.variants(STEP)
    assert p.stats.from_model == 0 and len(v["rewrites"]) == 4 and _all_distinct(v)
    assert any("timed out" in n for n in p.stats.notes), p.stats.notes
    assert not list((tmp_path / "c2").glob("*.json"))  # a failed request is not cached


def _labels_doc() -> dict[str, Any]:
    from schemas.labels import render_sentence

    def step(sid: str, a: int, b: int, primitive: str, hand: str, obj: str) -> dict[str, Any]:
        return {
            "step_id": sid,
            "clip_id": "c0",
            "frame_start": a,
            "frame_end": b,
            "hand": hand,
            "object": obj,
            "primitive": primitive,
            "sentence": render_sentence(primitive, obj, hand),
            "variants": {"rewrites": [], "simplified": []},
            "provenance": {"labeler": "heuristic:test", "edited_fields": []},
        }

    return {
        "schema_version": "1.0",
        "episode_id": "sess-0001_ep0001",
        "frame_count": 300,
        "source": {"session_id": "sess-0001", "episode_file": "sess-0001_ep0001.mcap"},
        "clips": [{"clip_id": "c0", "frame_start": 0, "frame_end": 300, "task_id": "A012",
                   "instruction": "Put the red cup on the plate."}],
        "steps": [step("s0", 0, 120, "lift", "right", "red cup"),
                  step("s1", 120, 300, "wipe", "both", "plate")],
    }  # fmt: skip


def test_augment_cli_llm_backend(
    server: Callable[..., _Server], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from schemas.labels import LabelsDocument, load_labels, save_labels

    def reply(body: dict[str, Any]) -> tuple[str, float]:
        asked = json.loads(body["messages"][1]["content"])
        if asked["instruction"] == SENTENCE:
            return json.dumps({"rewrites": GOOD_REWRITES * 4, "simplified": GOOD_SIMPLIFIED}), 0.0
        return "{not json", 0.0

    srv = server(reply)
    sidecar = tmp_path / "labels" / "sess-0001_ep0001.labels.json"
    sidecar.parent.mkdir()
    save_labels(sidecar, LabelsDocument.from_json(_labels_doc()))
    monkeypatch.setenv("UMI_LLM_BASE_URL", srv.url)
    monkeypatch.setenv("UMI_LLM_MODEL", "test-llm")
    res = RUNNER.invoke(app, ["augment", str(sidecar), "--backend", "llm"])
    assert res.exit_code == 0, res.output
    doc = load_labels(sidecar)
    lift, wipe = doc.steps
    assert list(lift.variants.rewrites[:4]) == GOOD_REWRITES
    for st in doc.steps:
        assert len(st.variants.rewrites) == 16 and len(st.variants.simplified) == 3
    assert "filled from the grammar" in res.output and "requests sent" in res.output
    sent = len(srv.requests)
    assert sent == 4  # each step asked twice: too few distinct variants, then malformed
    res = RUNNER.invoke(app, ["augment", str(sidecar), "--backend", "llm"])
    assert res.exit_code == 0 and len(srv.requests) == sent  # all from the cache
    assert load_labels(sidecar) == doc
    assert (tmp_path / "labels" / ".llm-cache").is_dir()
    monkeypatch.delenv("UMI_LLM_BASE_URL")
    res = RUNNER.invoke(app, ["augment", str(sidecar), "--backend", "llm"])
    assert res.exit_code == 2 and "UMI_LLM_BASE_URL" in res.output
