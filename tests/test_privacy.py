"""Pseudonyms, the output privacy scanner and face blurring (real photos from scikit-image)."""

from __future__ import annotations

import io
import json
import tarfile

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from curate.privacy_scan import jpeg_metadata_segments, scan_outputs
from schemas.privacy import PSEUDONYM_RE, is_pseudonym, pseudonym

SECRET = "a-long-enough-test-secret-0123456789"


def test_pseudonym_is_keyed_stable_and_documented_shape():
    p = pseudonym("op-42", SECRET)
    assert PSEUDONYM_RE.match(p) and is_pseudonym(p) and len(p) == len("anon-") + 16
    assert p == pseudonym("op-42", SECRET.encode())
    assert p != pseudonym("op-43", SECRET)
    assert p != pseudonym("op-42", SECRET + "x")
    assert "op-42" not in p
    with pytest.raises(ValueError, match="too short"):
        pseudonym("op-42", "short")
    with pytest.raises(ValueError):
        pseudonym("", SECRET)


def _jpeg(exif: bool) -> bytes:
    img = Image.fromarray(np.full((16, 16, 3), 128, np.uint8))
    buf = io.BytesIO()
    if exif:
        ex = Image.Exif()
        ex[0x010F] = "CameraMaker"  # Make; a GPS IFD would sit in the same APP1 block
        img.save(buf, "JPEG", exif=ex.tobytes())
    else:
        img.save(buf, "JPEG")
    return buf.getvalue()


def test_scan_finds_every_planted_leak(tmp_path, sim_episodes):
    assert jpeg_metadata_segments(_jpeg(True)) == ["Exif"]
    assert jpeg_metadata_segments(_jpeg(False)) == []
    clean = tmp_path / "clean"
    clean.mkdir()
    pq.write_table(pa.table({"collector_id": [pseudonym("op-42", SECRET)]}), clean / "c.parquet")
    with tarfile.open(clean / "shard-000000.tar", "w") as tf:
        for name, data in (("k.image.jpg", _jpeg(False)), ("k.meta.json", b'{"episode": "e"}')):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    assert scan_outputs([clean], ["op-42"], host_names=["rig-pc-07"]) == []

    bad = tmp_path / "bad"
    bad.mkdir()
    pq.write_table(pa.table({"collector_id": ["op-42"]}), bad / "c.parquet")
    with tarfile.open(bad / "shard-000000.tar", "w") as tf:
        for name, data in (
            ("k.image.jpg", _jpeg(True)),
            ("k.meta.json", json.dumps({"host": "RIG-PC-07", "src": "/home/alice/x"}).encode()),
        ):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    found = [str(p) for p in scan_outputs([bad], ["op-42"], host_names=["rig-pc-07"])]
    assert any("c.parquet" in p and "field 'collector_id'" in p and "op-42" in p for p in found)
    assert any("k.image.jpg" in p and "Exif" in p for p in found)
    assert any("host name 'rig-pc-07'" in p for p in found)
    assert any("/home/alice" in p for p in found)

    # Real ingest outputs: the raw collector id of the session reaches none of them (MCAP
    # metadata and attachments, catalogs).
    session = json.loads((sim_episodes[0] / "session.json").read_text())
    assert scan_outputs([sim_episodes[1]], [session["collector_id"]], []) == []


def _hf_energy(img: np.ndarray) -> float:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return float(cv2.Laplacian(g, cv2.CV_32F).var())


def test_face_blurrer_on_real_photos():
    data = pytest.importorskip("skimage.data")
    from curate.faces import FaceBlurrer

    fb = FaceBlurrer()
    astronaut = data.astronaut()
    boxes = fb.detect(astronaut)
    # Eileen Collins' face is at about x 180..260, y 75..160 in this photo.
    face = [b for b in boxes if 150 < b[0] + b[2] / 2 < 260 and 80 < b[1] + b[3] / 2 < 170]
    assert face, boxes
    x, y, w, h = face[0]
    out = fb("right", astronaut)
    assert out.shape == astronaut.shape and out.dtype == np.uint8
    region = (slice(y, y + h), slice(x, x + w))
    assert _hf_energy(out[region]) < 0.1 * _hf_energy(astronaut[region])
    assert fb.detected["right"] >= 1
    for name in ("coffee", "chelsea", "rocket"):
        img = getattr(data, name)()
        assert fb("left", img) is img, name  # no face: the very same image back
