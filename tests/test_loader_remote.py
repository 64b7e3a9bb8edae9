# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""shard.loader over URLs: the project's shards served by a local HTTP server and read through
``pipe:``, sample for sample the local read; bad URLs; the bounded per-reader index cache."""

from __future__ import annotations

import gc
import http.server
import shutil
import sys
import threading
from functools import partial
from pathlib import Path

import pytest
import torch
from test_shard_support import labelled_episodes, written_shards  # noqa: F401 (fixtures)

from schemas.errors import MissingExtra, UserError
from shard.loader import MappedTarSamples, ShardReadError, make_train_dataset, shard_urls

SHARDS = 2  # shards of the fixture read each way


@pytest.fixture
def http_root(written_shards):
    """http://127.0.0.1:PORT serving the shard folder (a real server, in a thread)."""
    out, _ = written_shards
    handler = partial(QuietHandler, directory=str(out))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 (the base class's name)
        pass


def read_all(sources, **kw) -> list[dict]:
    ds = make_train_dataset(sources, batch_size=None, shuffle=0, resampled=False, **kw)
    return list(ds)


def assert_same_samples(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for name, value in x.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, y[name]), (x["__key__"], name)
            else:
                assert value == y[name], (x["__key__"], name)


def local_samples(out: Path) -> list[dict]:
    return read_all([shard_urls(out)[:SHARDS]])


@pytest.mark.skipif(shutil.which("curl") is None, reason="webdataset reads http: with curl")
def test_http_shards_read_like_the_local_files(written_shards, http_root):
    out, _ = written_shards
    names = [Path(u).name for u in shard_urls(out)[:SHARDS]]
    remote = read_all([[f"{http_root}/{n}" for n in names]])  # instructions.json beside them
    assert_same_samples(remote, local_samples(out))
    first, last = names[0].split("-")[1][:-4], names[-1].split("-")[1][:-4]
    braced = read_all(f"{http_root}/shard-{{{first}..{last}}}.tar")  # webdataset's brace rule
    assert_same_samples(braced, remote)


def test_pipe_shards_read_like_the_local_files(written_shards):
    out, _ = written_shards
    pipes = [f"pipe:cat {u}" for u in shard_urls(out)[:SHARDS]]
    assert_same_samples(read_all([pipes], instructions=[out]), local_samples(out))
    with pytest.raises(UserError, match=r"pipe:cat .*instructions="):
        make_train_dataset([pipes])  # a pipe has no folder of its own


@pytest.mark.skipif(shutil.which("curl") is None, reason="webdataset reads http: with curl")
def test_a_missing_remote_shard_is_an_error_naming_its_url(written_shards, http_root):
    out, _ = written_shards
    url = f"{http_root}/shard-999999.tar"
    with pytest.raises(ShardReadError, match="shard-999999.tar"):
        read_all([[url]], instructions=[out])
    with pytest.raises(ShardReadError, match="pipe:cat /nonexistent/shard.tar"):
        read_all([["pipe:cat /nonexistent/shard.tar"]], instructions=[out])


def test_unknown_schemes_and_missing_packages_are_named(written_shards):
    with pytest.raises(UserError, match=r"nosuch://bucket/shard-000000.tar.*scheme 'nosuch:'"):
        make_train_dataset("nosuch://bucket/shard-000000.tar")
    try:
        import s3fs  # noqa: F401
    except ImportError:
        with pytest.raises(MissingExtra, match=r"s3://bucket/shard-000000.tar.*s3fs.*\[remote\]"):
            make_train_dataset("s3://bucket/shard-000000.tar")


def open_maps(folder: Path) -> int:
    """Memory maps of files under ``folder`` in this process (Linux's /proc/self/maps)."""
    lines = Path("/proc/self/maps").read_text().splitlines()
    return len({line.split(maxsplit=5)[-1] for line in lines if str(folder) in line})


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts maps in /proc/self/maps")
def test_the_index_cache_is_bounded_and_closes_the_maps_it_evicts(written_shards, tmp_path):
    out, _ = written_shards
    first = shard_urls(out)[0]
    urls = []
    for i in range(7):  # more shards than the bound
        urls.append(str(tmp_path / f"shard-{i:06d}.tar"))
        shutil.copy(first, urls[-1])
    stage = MappedTarSamples(cache_size=3)
    held = next(iter(stage([{"url": urls[0]}])))  # a view of shard 0 outlives its eviction
    assert open_maps(tmp_path) == 1
    for url in urls[1:]:
        for sample in stage([{"url": url}]):
            assert sample["__url__"] == url
        assert len(stage._index) <= 3
        assert open_maps(tmp_path) <= 3 + 1  # the cached three, and shard 0 while held
    assert list(stage._index) == urls[-3:]
    assert open_maps(tmp_path) == 4
    del held, sample
    gc.collect()
    assert open_maps(tmp_path) == 3  # shard 0 unmapped with its last view
    stage.close()
    assert open_maps(tmp_path) == 0
    # a revisited shard after eviction reads the same samples again
    again = MappedTarSamples(cache_size=1)
    keys = [s["__key__"] for s in again([{"url": urls[0]}, {"url": urls[1]}, {"url": urls[0]}])]
    n = len(keys) // 3
    assert keys[:n] == keys[2 * n :] and open_maps(tmp_path) <= 1
