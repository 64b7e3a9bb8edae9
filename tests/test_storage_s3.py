# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""Commands writing to ``s3://`` on a real S3-compatible server (moto's, on 127.0.0.1, started
here): the objects are byte for byte the files the same command writes to a folder; a server that
dies mid-upload leaves only whole objects and a re-run completes; a re-run with nothing changed
sends no PUT. Requests are counted on the server side (a WSGI wrapper around moto's app)."""

from __future__ import annotations

import itertools
import json
import shutil
import socket
import threading
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
from test_loader_remote import assert_same_samples, read_all
from test_shard_support import labelled_episodes, shard_options, written_shards  # noqa: F401

pytest.importorskip("s3fs")
pytest.importorskip("moto")

from moto.moto_server.werkzeug_app import (  # noqa: E402
    DomainDispatcherApplication,
    MotoRequestHandler,
    create_backend_app,
)
from werkzeug.serving import make_server  # noqa: E402

from schemas.storage import StorageError, location  # noqa: E402


class S3Server:
    """moto's S3 on 127.0.0.1:PORT in a thread; counts requests by method; ``fail_after_puts=K``
    stops the server when the (K+1)-th PUT arrives (that PUT is refused), as a store that dies."""

    def __init__(self) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.app = DomainDispatcherApplication(create_backend_app)
        self.requests: Counter[str] = Counter()
        self.fail_after_puts: int | None = None
        self.server = None
        self.root = ""  # s3://BUCKET of the test

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __call__(self, environ, start_response):
        method = environ["REQUEST_METHOD"]
        if method == "PUT" and self.fail_after_puts is not None:
            if self.requests["PUT"] >= self.fail_after_puts:
                threading.Thread(target=self.stop, daemon=True).start()
                start_response("500 Internal Server Error", [("Content-Length", "0")])
                return [b""]
        self.requests[method] += 1
        return self.app(environ, start_response)

    def start(self) -> None:
        self.fail_after_puts = None
        self.server = make_server(
            "127.0.0.1", self.port, self, threaded=True, request_handler=MotoRequestHandler
        )
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        if self.server is not None:
            server, self.server = self.server, None
            server.shutdown()
            server.server_close()


_BUCKETS = itertools.count()


@pytest.fixture
def s3(monkeypatch, tmp_path):
    """A fresh bucket on a running server; the AWS_* variables point at it."""
    import s3fs

    server = S3Server()
    server.start()
    for k, v in {
        "AWS_ENDPOINT_URL": server.url,
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_CONFIG_FILE": str(tmp_path / "no-aws-config"),
        "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "no-aws-credentials"),
        "UMI_SCRATCH": str(tmp_path / "scratch"),
    }.items():
        monkeypatch.setenv(k, v)
    s3fs.S3FileSystem.clear_instance_cache()
    bucket = f"umi-test-{next(_BUCKETS)}"  # moto's objects live as long as the process
    location(f"s3://{bucket}").fs.mkdir(bucket)
    server.root = f"s3://{bucket}"
    yield server
    server.stop()
    s3fs.S3FileSystem.clear_instance_cache()


def objects(url: str) -> dict[str, bytes]:
    loc = location(url)
    return {rel: loc.child(rel).read_bytes() for rel in loc.listing()}


def files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def upload(folder: Path, url: str) -> None:
    loc = location(url)
    for rel, data in files(folder).items():
        loc.put_bytes(rel, data)


# -- ingest ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def raw_session(tmp_path_factory) -> Path:
    """A small simulated raw session (15 s, 320x240): real MP4s, tracker logs, two episodes."""
    from umi_sim.session import SimConfig, simulate

    root = tmp_path_factory.mktemp("raw")
    config = SimConfig(seed=8, minutes=0.25, resolution=(320, 240), task_id="F010")
    return simulate(root / "s", config).session_dir


def test_ingest_to_s3_is_the_folder_byte_for_byte_and_a_rerun_sends_no_put(
    s3, raw_session, tmp_path
):
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions

    folder = tmp_path / "out"
    local = ingest_many([raw_session], folder, IngestOptions())
    remote = ingest_many([raw_session], f"{s3.root}/out", IngestOptions())
    assert [o.status for o in local] == [o.status for o in remote] == ["ingested"], remote[0].reason
    expected = files(folder)
    assert any(k.endswith(".mcap") for k in expected) and "episodes.parquet" in expected
    assert objects(f"{s3.root}/out") == expected
    puts = s3.requests["PUT"]
    again = ingest_many([raw_session], f"{s3.root}/out", IngestOptions())
    assert [o.status for o in again] == ["skipped"]
    assert s3.requests["PUT"] == puts  # nothing uploaded
    assert objects(f"{s3.root}/out") == expected


def test_ingest_reads_raw_sessions_from_s3(s3, raw_session, tmp_path):
    from umi_ingest.run import find_sessions, ingest_many
    from umi_ingest.session import IngestOptions

    upload(raw_session, f"{s3.root}/raw/{raw_session.name}")
    sources = find_sessions([f"{s3.root}/raw"])
    assert sources == [f"{s3.root}/raw/{raw_session.name}"]
    ingest_many(sources, tmp_path / "from-s3", IngestOptions())
    ingest_many([raw_session], tmp_path / "from-disk", IngestOptions())
    a, b = files(tmp_path / "from-s3"), files(tmp_path / "from-disk")
    # The sessions row names its source as given; everything else is the same bytes.
    differ = {k for k in a if a[k] != b.get(k)}
    assert a.keys() == b.keys() and differ <= {"sessions.parquet"} | {
        k for k in a if k.startswith("catalog_parts/")
    }
    assert not any(k.endswith(".mcap") for k in differ)


def test_a_store_that_dies_mid_ingest_leaves_whole_objects_and_a_rerun_completes(
    s3, raw_session, tmp_path
):
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions

    folder = tmp_path / "out"
    ingest_many([raw_session], folder, IngestOptions())
    expected = files(folder)
    s3.fail_after_puts = s3.requests["PUT"] + 1  # the first episode goes up, then the store dies
    with pytest.raises(StorageError):
        ingest_many([raw_session], f"{s3.root}/out", IngestOptions())
    s3.start()
    seen = objects(f"{s3.root}/out")
    assert seen and all(seen[k] == expected[k] for k in seen)  # whole objects only
    assert not any(k.startswith("catalog_parts/") for k in seen)  # the session is not done
    again = ingest_many([raw_session], f"{s3.root}/out", IngestOptions())
    assert [o.status for o in again] == ["ingested"]
    assert objects(f"{s3.root}/out") == expected


# -- shard ----------------------------------------------------------------------------------------
def _without_time(data: bytes) -> dict:
    doc = json.loads(data)
    doc.pop("created_at_utc")
    return doc


def _same_set(got: dict[str, bytes], expected: dict[str, bytes]) -> None:
    assert got.keys() == expected.keys()
    for k in expected:
        if k == "manifest.json":
            assert _without_time(got[k]) == _without_time(expected[k])
        else:
            assert got[k] == expected[k], k


def test_shard_from_and_to_s3_is_the_folder_and_a_rerun_sends_no_put(
    s3, labelled_episodes, written_shards
):
    from shard.run import run_shard

    _, episodes, labels = labelled_episodes
    folder, _ = written_shards
    upload(episodes, f"{s3.root}/episodes")
    upload(labels, f"{s3.root}/labels")
    options = replace(shard_options(labels), labels_dir=f"{s3.root}/labels")
    account = run_shard([f"{s3.root}/episodes"], f"{s3.root}/shards", options)
    assert account.ok and not account.up_to_date
    _same_set(objects(f"{s3.root}/shards"), files(folder))
    puts = s3.requests["PUT"]
    again = run_shard([f"{s3.root}/episodes"], f"{s3.root}/shards", options)
    assert again.up_to_date and s3.requests["PUT"] == puts


def test_a_store_that_dies_mid_publish_leaves_no_manifest_and_a_rerun_completes(
    s3, labelled_episodes, written_shards
):
    from shard.run import run_shard

    _, episodes, labels = labelled_episodes
    folder, _ = written_shards
    expected = files(folder)
    s3.fail_after_puts = s3.requests["PUT"] + 2
    with pytest.raises(StorageError):
        run_shard([episodes], f"{s3.root}/shards", shard_options(labels))
    s3.start()
    seen = objects(f"{s3.root}/shards")
    assert len(seen) == 2 and "manifest.json" not in seen
    assert all(seen[k] == expected[k] for k in seen)
    run_shard([episodes], f"{s3.root}/shards", shard_options(labels))
    _same_set(objects(f"{s3.root}/shards"), expected)


# -- annotate -------------------------------------------------------------------------------------
def test_annotate_labels_to_s3_are_the_folder_labels_and_a_rerun_sends_no_put(
    s3, sim_episodes, tmp_path
):
    from typer.testing import CliRunner

    from umi.cli import app

    _, episodes = sim_episodes
    mcaps = tmp_path / "eps"
    mcaps.mkdir()
    for p in episodes.glob("*.mcap"):
        shutil.copy(p, mcaps / p.name)
    upload(mcaps, f"{s3.root}/eps")
    runner = CliRunner()
    r = runner.invoke(app, ["annotate", "tasks", str(mcaps)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["annotate", "tasks", f"{s3.root}/eps"])
    assert r.exit_code == 0, r.output
    local = {k: v for k, v in files(mcaps).items() if k.endswith(".labels.json")}
    remote = {k: v for k, v in objects(f"{s3.root}/eps").items() if k.endswith(".labels.json")}
    assert local and remote == local
    labels = tmp_path / "labels"
    r = runner.invoke(app, ["annotate", "tasks", str(mcaps), "--labels-dir", str(labels)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        app, ["annotate", "tasks", f"{s3.root}/eps", "--labels-dir", f"{s3.root}/labels"]
    )
    assert r.exit_code == 0, r.output
    assert objects(f"{s3.root}/labels") == files(labels) != {}
    puts = s3.requests["PUT"]
    r = runner.invoke(
        app, ["annotate", "tasks", f"{s3.root}/eps", "--labels-dir", f"{s3.root}/labels"]
    )
    assert r.exit_code == 0, r.output
    assert s3.requests["PUT"] == puts


# -- training side --------------------------------------------------------------------------------
def test_loader_and_tokenizer_read_shards_from_s3(s3, written_shards):
    from tokenizer.sources import load_shards

    folder, _ = written_shards
    upload(folder, f"{s3.root}/shards")
    remote = [f"{s3.root}/shards/{p.name}" for p in sorted(folder.glob("shard-*.tar"))[:2]]
    local = [str(p) for p in sorted(folder.glob("shard-*.tar"))[:2]]
    assert_same_samples(read_all([remote]), read_all([local]))
    a, b = load_shards(f"{s3.root}/shards"), load_shards(folder)
    assert (a.chunks == b.chunks).all() and a.episode_ids == b.episode_ids
    assert (a.train_episodes, a.val_episodes) == (b.train_episodes, b.val_episodes)
    assert a.account == b.account
