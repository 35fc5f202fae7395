"""The decoded-image cache (pipelines/image_cache.py): decode once, same pixels, same training,
safe with concurrent writers, never trusts a missing hash."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bddoia_tools.pipelines.data import (
    ImageItems,
    ImageStore,
    base_entries,
    grid_proposals,
    load_split,
    read_image,
    resize,
)
from bddoia_tools.pipelines.image_cache import ImageCache, attach_image_cache, cache_key, item_key

SIZE = (48, 32)


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    from test_train import make_toy

    return make_toy(tmp_path_factory.mktemp("toy_ic"), n={"train": 24, "val": 8, "test": 8})


def _files(data):
    return [data.image_file(i) for i in range(len(data))]


def test_fill_decodes_once_and_gives_the_decoded_pixels(toy, tmp_path):
    data = load_split(toy, "train")
    cache = ImageCache(tmp_path / "c", SIZE)
    shas = list(data.table["sha256"])
    first = cache.fill(_files(data), shas, workers=2)
    assert (first["decoded"], first["reused"]) == (24, 0)
    again = ImageCache(tmp_path / "c", SIZE).fill(_files(data), shas, workers=2)
    assert (again["decoded"], again["reused"]) == (0, 24)
    imgs = cache.images(shas)
    assert len(imgs) == 24
    for i in (0, 7, 23):
        assert imgs[i].dtype == np.uint8 and imgs[i].shape == (32, 48, 3)
        np.testing.assert_array_equal(imgs[i], resize(read_image(data.image_file(i)), SIZE))
    assert isinstance(imgs[0].base, np.memmap) or isinstance(imgs[0], np.memmap)
    # one shard + one index file per write; another size is another folder
    assert len(list(cache.dir.glob("shard-*.image.npy"))) == 1
    assert len(list(cache.dir.glob("index-*.parquet"))) == 1
    assert cache_key((48, 32))[0] != cache_key((32, 48))[0]
    assert item_key("ab" * 32, (48, 32)) != item_key("ab" * 32, (32, 48))


def test_fill_counts_images_not_chunks_and_stores_across_chunk_ends(toy, tmp_path, monkeypatch):
    # a chunk of 5 images: the progress counts the 24 images (a line can come within its
    # interval however large a chunk is), and the last, partial chunk is stored too
    from bddoia_tools.pipelines import image_cache as IC

    monkeypatch.setattr(IC, "CHUNK_BYTES", 5 * SIZE[0] * SIZE[1] * 3)
    seen = []

    def counting(it, total=None, desc="", unit="it", **kw):
        seen.append((total, unit))
        n = 0
        for x in it:
            n += 1
            yield x
        seen.append(n)

    monkeypatch.setattr(IC, "progress", counting)
    data = load_split(toy, "train")
    cache = ImageCache(tmp_path / "c", SIZE)
    shas = list(data.table["sha256"])
    assert cache.fill(_files(data), shas)["decoded"] == 24
    assert seen == [(24, "img"), 24]
    assert len(list(cache.dir.glob("shard-*.image.npy"))) == 5  # 5 + 5 + 5 + 5 + 4
    imgs = cache.images(shas)
    for i in (0, 4, 5, 19, 20, 23):
        np.testing.assert_array_equal(imgs[i], resize(read_image(data.image_file(i)), SIZE))


def test_duplicate_hashes_decode_once_and_missing_hashes_are_never_cached(toy, tmp_path):
    data = load_split(toy, "train")
    shas = list(data.table["sha256"])[:6]
    shas[1] = shas[0]  # the same bytes twice (a duplicate): one decode
    shas[2] = None  # no hash: not cached under a guess
    shas[3] = float("nan")
    files = _files(data)[:6]
    st = ImageCache(tmp_path / "c", SIZE).fill(files, shas)
    assert (st["decoded"], st["reused"]) == (3, 1)
    imgs = ImageCache(tmp_path / "c", SIZE).images(shas)
    assert sorted(i for i in range(6) if i in imgs) == [0, 1, 4, 5]


def test_store_reads_the_cache_and_ag_applies_to_cached_pixels(toy, tmp_path):
    data = load_split(toy, "train")
    props = grid_proposals(len(data), SIZE, 4)
    plain = ImageItems(ImageStore(data, SIZE), props, base_entries(data), augment=True, seed=3)
    store = ImageStore(data, SIZE)
    st = attach_image_cache(store, tmp_path / "c", workers=2)
    assert st["decoded"] == 24
    cached = ImageItems(store, props, base_entries(data), augment=True, seed=3)
    for epoch in (0, 1):
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        a, b = plain.batch(list(range(24))), cached.batch(list(range(24)))
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    # the store never decodes again: the image files can go
    assert store._cache == {}
    assert store.get(5).flags.writeable is False


def test_concurrent_writers_and_a_killed_writer(toy, tmp_path):
    data = load_split(toy, "train")
    shas = list(data.table["sha256"])
    files = _files(data)
    errors = []

    def fill(lo, hi):
        try:
            ImageCache(tmp_path / "c", SIZE).fill(files[lo:hi], shas[lo:hi], workers=1)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=fill, args=r) for r in ((0, 16), (8, 24), (0, 24))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    cache = ImageCache(tmp_path / "c", SIZE)
    # a writer killed after its shard but before its index: readers never see it
    np.save(cache.dir / "shard-deadbeefdeadbeef.image.npy", np.zeros((1, 32, 48, 3), np.uint8))
    imgs = cache.images(shas)
    assert len(imgs) == 24
    for i in range(24):
        np.testing.assert_array_equal(imgs[i], resize(read_image(files[i]), SIZE))
    assert cache.fill(files, shas)["decoded"] == 0


def test_a_bad_image_is_an_error_naming_the_file(toy, tmp_path):
    from bddoia_tools.errors import ManifestError

    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(ManifestError, match=r"bad\.png: not a decodable image"):
        ImageCache(tmp_path / "c", SIZE).fill([bad], ["0" * 64])


def test_training_with_the_cache_equals_training_without(toy, tmp_path, capsys):
    from test_train import _cfg

    from bddoia_tools.pipelines.train import train

    runs = {}
    for name, on in (("with", True), ("without", False)):
        s = train(_cfg(toy, tmp_path / name, image_size=SIZE, epochs=2, image_cache=on,
                       augment=True, cache_dir=str(tmp_path / f"cache-{name}")))
        assert s.cached_features is False
        runs[name] = pd.read_parquet(Path(s.out) / "metrics.parquet")
        err = capsys.readouterr().err
        assert "threads: " in err and "torch 1 threads" in err  # _cfg asks for 1
        # 24 images / batch 8 = 3 batches: batch 0 warms up, 1-2 are timed
        assert ("per epoch of training steps x 2 epochs" in err
                and "(measured on 2 batches; validation extra)" in err)
        assert ("image cache: decoded 24 train images once" in err) == on
    cols = ["train_loss", "val_loss", "val_auc"]
    pd.testing.assert_frame_equal(runs["with"][cols], runs["without"][cols])
    assert list((tmp_path / "cache-with").glob("images-*/index-*.parquet"))
    assert not list((tmp_path / "cache-without").glob("images-*"))
