"""schemas.shard_format: samples written with webdataset's TarWriter, read back raw, validated."""

import io
import json
import pickle

import cv2
import numpy as np
import pytest
import webdataset as wds
from scipy.spatial.transform import Rotation

from schemas import shard_format as S
from schemas.actions import action_chunk
from schemas.poses import make_T


def npy(a: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=allow_pickle)
    return buf.getvalue()


def jpeg(h: int = 384, w: int = 768, channels: int = 3) -> bytes:
    img = np.full((h, w, channels) if channels > 1 else (h, w), 128, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def make_sample(frame: int = 0) -> dict:
    n = 40
    R = Rotation.from_rotvec(np.outer(np.linspace(0, 0.5, n), [0, 0, 1])).as_matrix()
    T = make_T(R, np.outer(np.linspace(0, 0.1, n), [1, 0, 0]))
    width = np.linspace(0.01, 0.08, n)
    action = action_chunk(T, width, T, width[::-1].copy(), frame)
    meta = {
        "sub_task_instruction_key": "sess-0001_ep0003/s0",
        "episode": "sess-0001_ep0003",
        "frame": frame,
        "session": "sess-0001",
        "step_id": "s0",
        "t_ns": 1_700_000_000_000_000_000 + frame * 33_333_333,
        "schema_version": "1.0",
        "arms": ["right", "left"],
    }
    return {
        "__key__": S.sample_key("sess-0001_ep0003", frame),
        S.IMAGE_EXT: jpeg(),
        S.ACTION_EXT: npy(action),
        S.ACTION_TOKEN_EXT: npy(np.arange(27, dtype=np.int16) * 37),
        S.META_EXT: json.dumps(meta).encode(),
    }


def write_and_read(path, samples) -> list[dict]:
    with wds.TarWriter(str(path), mtime=0) as sink:
        for s in samples:
            sink.write(s)
    return list(wds.WebDataset(str(path), shardshuffle=False))  # no .decode(): raw bytes


def test_constants():
    assert S.shard_name(0) == "shard-000000.tar" and S.shard_name(12) == "shard-000012.tar"
    assert S.IMAGE_SHAPE == (384, 768, 3) and S.ACTION_SHAPE == (24, 20)
    assert S.TOKEN_SHAPE == (27,) and (S.TOKEN_MIN, S.TOKEN_MAX) == (0, 1023)
    assert S.sample_key("sess-0001_ep0003", 7) == "sess-0001_ep0003_000007"
    assert S.instruction_key("sess-0001_ep0003", "s0") == "sess-0001_ep0003/s0"
    with pytest.raises(ValueError, match="invalid sample key"):
        S.sample_key("ep.3", 0)


def test_valid_samples_round_trip_through_a_real_tar(tmp_path):
    path = tmp_path / S.shard_name(0)
    samples = write_and_read(path, [make_sample(f) for f in (0, 5, 10)])
    assert [s["__key__"] for s in samples] == [f"sess-0001_ep0003_{f:06d}" for f in (0, 5, 10)]
    for s in samples:
        assert isinstance(s[S.ACTION_EXT], bytes)
        assert S.validate_sample(s, str(path), require_tokens=True) == []
    # A fixed mtime and order give byte-identical shards.
    again = tmp_path / "again.tar"
    write_and_read(again, [make_sample(f) for f in (0, 5, 10)])
    assert again.read_bytes() == path.read_bytes()


def _replace(ext, value):
    def mutate(s):
        s[ext] = value
        return s

    return mutate


def _meta(**changes):
    def mutate(s):
        meta = json.loads(s[S.META_EXT])
        for k, v in changes.items():
            if v is None:
                meta.pop(k)
            else:
                meta[k] = v
        s[S.META_EXT] = json.dumps(meta).encode()
        return s

    return mutate


def _action(fn):
    def mutate(s):
        s[S.ACTION_EXT] = npy(fn(np.load(io.BytesIO(s[S.ACTION_EXT]))))
        return s

    return mutate


def _drop(ext):
    def mutate(s):
        del s[ext]
        return s

    return mutate


def _gripper(a):
    a = a.copy()
    a[3, 9] = 0.2
    return a


def _rot(a):
    a = a.copy()
    a[0, 3:6] *= 1.5
    return a


BAD = [
    ("action shape", _action(lambda a: a[:10]), S.ACTION_EXT, "expected float32 (24, 20)"),
    ("action dtype", _action(lambda a: a.astype(np.float64)), S.ACTION_EXT, "float64"),
    ("action nan", _action(lambda a: np.where(a == a[0, 0], np.nan, a).astype(np.float32)),
     S.ACTION_EXT, "non-finite"),
    ("gripper range", _action(_gripper), S.ACTION_EXT, "right gripper width"),
    ("rot6d not orthonormal", _action(_rot), S.ACTION_EXT, "right rot6d columns are not"),
    ("pickled npy", _replace(S.ACTION_EXT, npy(np.array([{"a": 1}], dtype=object), True)),
     S.ACTION_EXT, "does not decode"),
    ("token range", _replace(S.ACTION_TOKEN_EXT, npy(np.full(27, 1024, np.int16))),
     S.ACTION_TOKEN_EXT, "outside 0..1023"),
    ("token negative", _replace(S.ACTION_TOKEN_EXT, npy(np.full(27, -1, np.int16))),
     S.ACTION_TOKEN_EXT, "outside 0..1023"),
    ("token dtype", _replace(S.ACTION_TOKEN_EXT, npy(np.zeros(27, np.int64))),
     S.ACTION_TOKEN_EXT, "expected int16 (27,)"),
    ("image size", _replace(S.IMAGE_EXT, jpeg(384, 384)), S.IMAGE_EXT, "(384, 384, 3)"),
    ("image gray", _replace(S.IMAGE_EXT, jpeg(channels=1)), S.IMAGE_EXT, "(384, 768, 1)"),
    ("image png", _replace(S.IMAGE_EXT, cv2.imencode(".png", np.zeros((384, 768, 3), np.uint8))[1]
                           .tobytes()), S.IMAGE_EXT, "not a JPEG"),
    ("image truncated", _replace(S.IMAGE_EXT, b"\xff\xd8\xff\xe0garbage"), S.IMAGE_EXT,
     "does not decode"),
    ("meta missing key", _meta(step_id=None), S.META_EXT, "meta.json has no 'step_id'"),
    ("meta frame type", _meta(frame="7"), S.META_EXT, "'frame' is '7', expected int"),
    ("meta major version", _meta(schema_version="2.0"), S.META_EXT, "schema_version 2.0"),
    ("meta arms", _meta(arms=["middle"]), S.META_EXT, "'arms'"),
    ("meta not json", _replace(S.META_EXT, b"{nope"), S.META_EXT, "does not decode"),
    ("missing action", _drop(S.ACTION_EXT), S.ACTION_EXT, "missing action.npy"),
    ("pickle extension", _replace("extra.pkl", pickle.dumps({"a": 1})), "extra.pkl",
     "pickle-based extension"),
    ("pth extension", _replace("pth", b"\x80\x04"), "pth", "pickle-based extension"),
]  # fmt: skip


@pytest.mark.parametrize(("name", "mutate", "field", "text"), BAD, ids=[b[0] for b in BAD])
def test_bad_samples_through_a_real_tar(tmp_path, name, mutate, field, text):
    path = tmp_path / "shard-000000.tar"
    (sample,) = write_and_read(path, [mutate(make_sample())])
    problems = S.validate_sample(sample, str(path), require_tokens=True)
    hits = [p for p in problems if p.field == field and text in p.message]
    assert hits, "\n".join(map(str, problems)) or "no problems"
    assert hits[0].file == str(path) and hits[0].where == "sample sess-0001_ep0003_000000"


def test_dotted_key_is_caught_after_webdataset_splits_it(tmp_path):
    path = tmp_path / "shard-000000.tar"
    sample = make_sample()
    sample["__key__"] = "sess-0001.ep0003_000000"
    (read,) = write_and_read(path, [sample])
    assert read["__key__"] == "sess-0001"  # webdataset split at the first dot
    messages = [p.message for p in S.validate_sample(read, str(path))]
    assert any("the sample key contains a dot" in m for m in messages), messages
    assert any("missing image.jpg" in m for m in messages)
    # Given directly (a writer checking before it writes), the key itself is refused.
    direct = S.validate_sample(sample, "w")
    assert [p.field for p in direct] == ["__key__"]
    assert "no dots" in direct[0].message


def test_tokens_optional_unless_required_and_decoded_values_refused():
    sample = make_sample()
    del sample[S.ACTION_TOKEN_EXT]
    assert S.validate_sample(sample, "s") == []
    assert "missing action_token.npy" in str(S.validate_sample(sample, "s", require_tokens=True)[0])
    sample[S.ACTION_EXT] = np.zeros((24, 20), np.float32)  # a decoded array, not bytes
    assert "expected raw bytes" in S.validate_sample(sample, "s")[0].message


def test_validate_instructions():
    assert S.validate_instructions({"e/s0": "Pick up the cup."}, "instructions.json") == []
    assert S.validate_instructions({"e/s0": ["a", "b"]}, "i.json", augmented=True) == []
    bad = S.validate_instructions({"e/s0": " ", "e/s1": ["x"]}, "instructions.json")
    assert [p.field for p in bad] == ["e/s0", "e/s1"]
    assert S.validate_instructions({"e/s0": []}, "i.json", augmented=True)[0].message.startswith(
        "expected a non-empty list"
    )
    assert S.validate_instructions(["x"], "i.json")[0].where == "$"
