"""schemas.labels: the labels sidecar, its records, its validator, atomic save, the sentence renderer."""

import json
from dataclasses import FrozenInstanceError, replace
from pathlib import Path

import pytest

from schemas import labels as L
from schemas.problems import ValidationError
from schemas.versioning import SchemaVersionError


def make_doc() -> dict:
    def step(sid, a, b, primitive, hand="right", obj="red cup"):
        return {
            "step_id": sid,
            "clip_id": "c0" if b <= 200 else "c1",
            "frame_start": a,
            "frame_end": b,
            "hand": hand,
            "object": obj,
            "primitive": primitive,
            "sentence": L.render_sentence(primitive, obj, hand),
            "variants": {"rewrites": ["With the right hand, lift the red cup."], "simplified": []},
            "provenance": {"labeler": "vlm:test", "edited_fields": []},
        }

    return {
        "schema_version": "1.0",
        "episode_id": "sess-0001_ep0003",
        "frame_count": 300,
        "source": {"session_id": "sess-0001", "episode_file": "sess-0001_ep0003.mcap"},
        "clips": [
            {"clip_id": "c0", "frame_start": 0, "frame_end": 200, "task_id": "A012",
             "instruction": "Put the red cup on the plate."},
            {"clip_id": "c1", "frame_start": 200, "frame_end": 300, "task_id": "A012",
             "instruction": "Wipe the plate."},
        ],
        "steps": [
            step("s0", 0, 120, "lift"),
            step("s1", 120, 200, "place"),
            step("s2", 210, 300, "wipe", hand="both", obj="plate"),
        ],
    }  # fmt: skip


def test_valid_document_has_no_problems():
    assert L.validate_labels(make_doc(), "x.labels.json") == []


def test_schema_vocabularies_match_the_module():
    schema = json.loads(L.SCHEMA_PATH.read_text())
    step = schema["$defs"]["step"]["properties"]
    assert tuple(step["primitive"]["enum"]) == L.PRIMITIVES
    assert tuple(step["hand"]["enum"]) == L.HANDS
    edit_enum = schema["$defs"]["provenance"]["properties"]["edited_fields"]["items"]["enum"]
    assert set(edit_enum) == set(L.CLIP_FIELDS) | set(L.STEP_FIELDS)


def _set(path, value):
    def mutate(doc):
        target = doc
        for p in path[:-1]:
            target = target[p]
        if value is _DELETE:
            del target[path[-1]]
        else:
            target[path[-1]] = value

    return mutate


_DELETE = object()

INVALID = [
    ("overlap", _set(["steps", 1, "frame_start"], 100), "$.steps[1]", "frame_start",
     "step 's1' [100, 200) overlaps step 's0' [0, 120)"),
    ("outside clip", _set(["steps", 1, "frame_end"], 250), "$.steps[1]", "frame_start",
     "step [120, 250) is outside its clip 'c0' [0, 200)"),
    ("past episode", _set(["clips", 1, "frame_end"], 301), "$.clips[1]", "frame_end",
     "frame_end 301 is past the episode's 300 frames"),
    ("empty range", _set(["steps", 0, "frame_end"], 0), "$.steps[0]", "frame_end",
     "empty range: frame_end 0 must be greater than frame_start 0"),
    ("negative frame", _set(["steps", 0, "frame_start"], -5), "$.steps[0].frame_start",
     "frame_start", "-5 is less than the minimum of 0"),
    ("unknown primitive", _set(["steps", 0, "primitive"], "grab"), "$.steps[0].primitive",
     "primitive", "'grab' is not one of: reach, grasp, lift"),
    ("unknown hand", _set(["steps", 2, "hand"], "third"), "$.steps[2].hand", "hand",
     "'third' is not one of: right, left, both"),
    ("empty sentence", _set(["steps", 0, "sentence"], "   "), "$.steps[0].sentence", "sentence",
     "empty text"),
    ("empty object", _set(["steps", 0, "object"], ""), "$.steps[0].object", "object",
     "empty text"),
    ("empty variant", _set(["steps", 0, "variants", "simplified"], ["ok", " "]),
     "$.steps[0].variants.simplified[1]", "simplified", "empty text"),
    ("empty instruction", _set(["clips", 0, "instruction"], ""), "$.clips[0].instruction",
     "instruction", "empty text"),
    ("duplicate step id", _set(["steps", 2, "step_id"], "s0"), "$.steps[2]", "step_id",
     "duplicate step_id 's0' (first at $.steps[0])"),
    ("duplicate clip id", _set(["clips", 1, "clip_id"], "c0"), "$.clips[1]", "clip_id",
     "duplicate clip_id 'c0' (first at $.clips[0])"),
    ("unknown clip", _set(["steps", 2, "clip_id"], "c9"), "$.steps[2]", "clip_id",
     "unknown clip_id 'c9'"),
    ("bad id", _set(["steps", 2, "step_id"], "s.2"), "$.steps[2].step_id", "step_id",
     "'s.2' is not a valid id"),
    ("missing field", _set(["steps", 1, "hand"], _DELETE), "$.steps[1]", "hand",
     "missing required field 'hand'"),
    ("missing variants list", _set(["steps", 1, "variants"], {"rewrites": []}),
     "$.steps[1].variants", "simplified", "missing required field 'simplified'"),
    ("wrong type", _set(["frame_count"], "300"), "$.frame_count", "frame_count",
     "'300' is not of type 'integer'"),
    ("edited clip field on a step", _set(["steps", 0, "provenance", "edited_fields"], ["task_id"]),
     "$.steps[0].provenance.edited_fields[0]", "edited_fields",
     "'task_id' is not a field of a step"),
    ("unknown edited field", _set(["steps", 0, "provenance", "edited_fields"], ["colour"]),
     "$.steps[0].provenance.edited_fields[0]", "edited_fields", "'colour' is not one of"),
    ("no labeler", _set(["steps", 0, "provenance"], {"edited_fields": []}),
     "$.steps[0].provenance", "labeler", "missing required field 'labeler'"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "mutate", "where", "field", "text"), INVALID, ids=[c[0] for c in INVALID]
)
def test_invalid_documents_are_reported_with_location(name, mutate, where, field, text):
    doc = make_doc()
    mutate(doc)
    problems = L.validate_labels(doc, "ep.labels.json")
    assert problems, name
    hits = [p for p in problems if p.where == where and p.field == field and text in p.message]
    assert hits, "\n".join(map(str, problems))
    assert all(p.file == "ep.labels.json" for p in problems)


def test_all_problems_reported_at_once():
    doc = make_doc()
    doc["steps"][0]["primitive"] = "grab"
    doc["steps"][2]["frame_end"] = 400
    doc["clips"][1]["instruction"] = ""
    assert len(L.validate_labels(doc, "f")) >= 3


def test_version_check():
    doc = make_doc()
    doc["schema_version"] = "1.7"  # a newer minor: accepted
    assert L.validate_labels(doc, "f") == []
    doc["schema_version"] = "2.0"
    with pytest.raises(
        SchemaVersionError, match=r"ep\.labels\.json: labels has schema_version 2\.0.*1\.0"
    ):
        L.validate_labels(doc, "ep.labels.json")
    del doc["schema_version"]
    with pytest.raises(SchemaVersionError, match="no schema_version"):
        L.validate_labels(doc, "ep.labels.json")


def test_save_load_round_trip_is_atomic_sorted_and_stable(tmp_path):
    path = tmp_path / "sess-0001_ep0003.labels.json"
    doc = L.LabelsDocument.from_json(make_doc())
    L.save_labels(path, doc)
    first = path.read_bytes()
    assert L.load_labels(path) == doc
    assert json.loads(first) == make_doc()
    L.save_labels(path, L.load_labels(path))
    assert path.read_bytes() == first  # byte-stable
    text = first.decode()
    assert text.endswith("}\n") and text.index('"clips"') < text.index('"episode_id"')
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left behind


def test_save_refuses_invalid_and_keeps_old_file(tmp_path):
    path = tmp_path / "e.labels.json"
    doc = L.LabelsDocument.from_json(make_doc())
    L.save_labels(path, doc)
    before = path.read_bytes()
    bad = replace(doc, steps=(replace(doc.steps[0], hand="third"), *doc.steps[1:]))
    with pytest.raises(ValidationError, match=r"\$\.steps\[0\]\.hand.*third"):
        L.save_labels(path, bad)
    assert path.read_bytes() == before
    assert len(list(tmp_path.iterdir())) == 1


def test_load_reports_bad_json_and_invalid_docs(tmp_path):
    path = tmp_path / "e.labels.json"
    path.write_text('{\n  "schema_version": "1.0",\n  oops\n}\n')
    with pytest.raises(ValidationError, match="line 3") as info:
        L.load_labels(path)
    assert info.value.problems[0].file == str(path)
    doc = make_doc()
    doc["steps"][1]["frame_start"] = 100
    path.write_text(json.dumps(doc))
    with pytest.raises(ValidationError, match="overlaps"):
        L.load_labels(path)


@pytest.mark.parametrize(
    ("args", "sentence"),
    [
        (("lift", "red cup", "right"), "Pick up the red cup using the right hand."),
        (("place", "the black knife", "left"), "Place the black knife using the left hand."),
        (("wipe", "table", "both"), "Wipe the table using both hands."),
        (("reach", "unknown", "right"), "Reach for the object using the right hand."),
        (("open", "  drawer ", "left"), "Open the drawer using the left hand."),
    ],
)
def test_render_sentence(args, sentence):
    assert L.render_sentence(*args) == sentence


def test_render_sentence_covers_every_primitive_and_refuses_unknown():
    for p in L.PRIMITIVES:
        assert L.render_sentence(p, "cup", "right").endswith("the cup using the right hand.")
    with pytest.raises(ValueError, match="unknown primitive"):
        L.render_sentence("grab", "cup", "right")
    with pytest.raises(ValueError, match="unknown hand"):
        L.render_sentence("grasp", "cup", "foot")


def test_sidecar_path_and_step_lookup():
    assert (
        L.labels_path_for("/d/sess-0001_ep0003.mcap").as_posix()
        == "/d/sess-0001_ep0003.labels.json"
    )
    doc = L.LabelsDocument.from_json(make_doc())
    assert doc.step_at_frame(0).step_id == "s0"
    assert doc.step_at_frame(119).step_id == "s0"
    assert doc.step_at_frame(120).step_id == "s1"  # half-open ranges
    assert doc.step_at_frame(205) is None  # the gap between s1 and s2


# --- the records ----------------------------------------------------------------------------------

# Written by save_labels before the labels were records (dict in, json.dumps out): optional fields,
# a clip's provenance with a reviewer, unsorted edited_fields, non-ASCII text, and keys this version
# does not know at every level (a later minor version may add them; readers keep them).
EXISTING = Path(__file__).parent / "fixtures" / "sess-0001_ep0003.labels.json"


def test_existing_file_loads_as_records_and_rewrites_byte_identical(tmp_path):
    doc = L.load_labels(EXISTING)
    assert doc.episode_id == "sess-0001_ep0003" and doc.frame_count == 300
    assert doc.labeled_at_utc == "2025-03-01T12:00:00Z"
    assert doc.source.brief.endswith("café table") and doc.source.extra == {"camera": "right"}
    clip = doc.clips[0]
    assert clip.provenance == L.Provenance("heuristic:motion-cues", ("frame_end",), "rev-7")
    s0, s1 = doc.steps
    assert (s0.hand, s0.object, s0.primitive) == ("right", "red cup", "lift")
    assert s0.variants.simplified == ("Pick up the cup.",) and len(s0.variants) == 2
    assert s0.variants.extra == {"language": "en"}
    assert s0.provenance.edited_fields == ("object", "hand")  # order as written
    assert s0.provenance.extra == {"confidence": 0.8}
    assert s1.extra == {"note": {"why": ["checked"]}} and s1.provenance.by_person
    assert doc.extra == {"reviewed": True}
    assert doc.to_json() == json.loads(EXISTING.read_text(encoding="utf-8"))
    out = tmp_path / EXISTING.name
    L.save_labels(out, doc)
    assert out.read_bytes() == EXISTING.read_bytes()
    assert doc.dumps().encode("utf-8") == EXISTING.read_bytes()


def test_records_round_trip_and_are_frozen():
    raw = make_doc()
    doc = L.LabelsDocument.from_json(raw, "x.labels.json")
    assert doc.to_json() == raw
    assert L.LabelsDocument.from_json(doc.to_json()) == doc
    assert list(doc.to_json()) == ["schema_version", "episode_id", "frame_count", "source", "clips",
                                   "steps"]  # fmt: skip
    assert list(doc.steps[0].to_json()) == ["step_id", *L.STEP_FIELDS, "provenance"]
    assert list(doc.clips[0].to_json()) == list(L.CLIP_FIELDS)  # no provenance: none written
    with pytest.raises(FrozenInstanceError):
        doc.steps[0].hand = "left"  # type: ignore[misc]


def test_records_built_in_code_save_as_the_format():
    step = L.Step(
        step_id="s0",
        clip_id="c0",
        frame_start=0,
        frame_end=10,
        hand="left",
        object="cup",
        primitive="grasp",
        sentence=L.render_sentence("grasp", "cup", "left"),
        variants=L.Variants(),
        provenance=L.Provenance("heuristic:test"),
    )
    doc = L.LabelsDocument(
        episode_id="e1",
        frame_count=10,
        source=L.Source("sess", "e1.mcap"),
        clips=(L.Clip("c0", 0, 10, "A001", "Grasp the cup."),),
        steps=(step,),
    )
    assert L.validate_labels(doc.to_json(), "e1") == []
    assert doc.to_json()["source"] == {"session_id": "sess", "episode_file": "e1.mcap"}
    assert doc.steps[0].to_json()["variants"] == {"rewrites": [], "simplified": []}
    assert doc.steps[0].to_json()["provenance"] == {
        "labeler": "heuristic:test",
        "edited_fields": [],
    }
    assert not step.provenance.by_person
    assert replace(step.provenance, reviewer="rev-1").by_person


@pytest.mark.parametrize(
    ("mutate", "where", "field", "text"),
    [
        (_set(["steps", 1, "frame_end"], 120.0), "$.steps[1].frame_end", "frame_end",
         "120.0 is not of type 'integer'"),
        (_set(["frame_count"], 300.0), "$.frame_count", "frame_count", "not of type 'integer'"),
        (_set(["steps", 0, "variants", "rewrites"], "Lift it."), "$.steps[0].variants.rewrites",
         "rewrites", "is not of type 'array'"),
        (_set(["source", "episode_sha256"], "abc"), "$.source.episode_sha256", "episode_sha256",
         "does not match"),
        (_set(["clips", 0, "provenance"], {"labeler": "x", "edited_fields": [], "reviewer": 7}),
         "$.clips[0].provenance.reviewer", "reviewer", "not of type 'string'"),
    ],
)  # fmt: skip
def test_loading_a_bad_field_names_the_file_and_the_path(tmp_path, mutate, where, field, text):
    raw = make_doc()
    mutate(raw)
    path = tmp_path / "e.labels.json"
    path.write_text(json.dumps(raw), encoding="utf-8")
    with pytest.raises(ValidationError) as info:
        L.load_labels(path)
    hits = [p for p in info.value.problems if (p.where, p.field) == (where, field)]
    assert hits and text in hits[0].message, str(info.value)
    assert f"{path}: {where}, field '{field}': " in str(info.value)


def test_load_refuses_another_major_version_and_a_non_object(tmp_path):
    path = tmp_path / "e.labels.json"
    path.write_text(json.dumps({**make_doc(), "schema_version": "2.0"}))
    with pytest.raises(SchemaVersionError, match="e.labels.json: labels has schema_version 2.0"):
        L.load_labels(path)
    path.write_text("[1, 2]")
    with pytest.raises(ValidationError, match=r"e\.labels\.json: \$: expected a JSON object"):
        L.load_labels(path)
