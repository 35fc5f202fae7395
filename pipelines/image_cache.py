"""The decoded-image cache: each image decoded and resized once, as uint8, for every epoch after.

A trainable backbone (``tiny`` without ``freeze_backbone``, or any run with random AG) cannot
use the feature cache: its features change every step. What stays fixed is the decoded,
resized image. So it is decoded once, stored as BGR uint8 ``(H, W, 3)`` in memory-mappable
``.npy`` shards, and read back by every epoch (and by the next run, phase 2, evaluation) without
touching the JPEG again. Random AG (brightness, contrast, colour, noise) and any fixed transform
(phase-2 AG) apply to the cached pixels afterwards (pipelines/data.py ``materialise``), so one
cached image serves every variant and every epoch.

It is the feature cache's own storage (:class:`bddoia_tools.pipelines.features.FeatureCache`: one shard and
one index file per write, random ids, written atomically, index last), so several processes
can fill one cache at once and a killed writer leaves nothing a reader sees::

    CACHE_DIR/images-<key>/spec.json               image size and resize method
    CACHE_DIR/images-<key>/shard-<id>.image.npy    (n, H, W, 3) uint8
    CACHE_DIR/images-<key>/index-<id>.parquet      item key -> (shard, row); written last

The folder key hashes the target size and the resize method; the item key is
``sha256(image sha256 | WxH | resize method)``, the image's content hash from ``bddoia clean``
(as the feature cache), so a renamed or copied image hits and a changed one misses.
The pixels are exactly those of decoding the file again (same OpenCV calls), so a run with the
cache trains exactly as one without it.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from bddoia_tools.pipelines.data import ImageStore, read_image, resize
from bddoia_tools.pipelines.features import FeatureCache
from bddoia_tools.progress import progress

#: Names the resize of :func:`bddoia_tools.pipelines.data.resize` (area when shrinking, linear when growing);
#: part of every key, so a change of method must change this string.
RESIZE_METHOD = "cv2-area-down-linear-up"
ARRAYS = ("image",)
#: Bytes of decoded pixels held in memory before a shard is written (bounds memory at any size).
CHUNK_BYTES = 128 * 2**20


def cache_key(image_size: tuple[int, int]) -> tuple[str, dict]:
    """The folder key for images resized to ``image_size = (W, H)``; returns ``(key, spec)``."""
    w, h = (int(v) for v in image_size)
    spec = {"kind": "decoded-bgr-uint8", "image_size": [w, h], "resize": RESIZE_METHOD}
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:20]
    return f"images-{digest}", spec


def item_key(image_sha256: str, image_size: tuple[int, int]) -> str:
    w, h = (int(v) for v in image_size)
    return hashlib.sha256(f"{image_sha256}|{w}x{h}|{RESIZE_METHOD}".encode()).hexdigest()


class CachedImages:
    """Row -> cached image (a read-only memory-mapped view), for the rows found in the cache."""

    def __init__(self, cache: FeatureCache, keys: Sequence[str | None]):
        valid = [i for i, k in enumerate(keys) if k is not None]
        shard, row = cache.lookup([keys[i] for i in valid])
        self._where = {i: (int(s), int(r)) for i, s, r in zip(valid, shard, row, strict=True)
                       if s >= 0}
        self._shards = {int(s): cache.load_shard(cache.shard_name(int(s)))["image"]
                        for s in set(shard.tolist()) if s >= 0}

    def __contains__(self, row: int) -> bool:
        return row in self._where

    def __len__(self) -> int:
        return len(self._where)

    def __getitem__(self, row: int) -> np.ndarray:
        s, r = self._where[row]
        return self._shards[s][r]


class ImageCache:
    """The decoded images of one size under ``root`` (see the module docstring)."""

    def __init__(self, root: str | Path, image_size: tuple[int, int]):
        self.size = (int(image_size[0]), int(image_size[1]))
        key, spec = cache_key(self.size)
        self.store = FeatureCache(root, key, spec, arrays=ARRAYS)

    @property
    def dir(self) -> Path:
        return self.store.dir

    def keys(self, shas: Sequence) -> list[str | None]:
        """Item keys of images with these content hashes (``None`` where a hash is missing:
        such a row is decoded from its file every time, never cached under a guess)."""
        out: list[str | None] = []
        for s in shas:
            ok = isinstance(s, str) and len(s) >= 16
            out.append(item_key(s, self.size) if ok else None)
        return out

    def fill(self, files: Sequence[Path], shas: Sequence, *, workers: int = 1,
             desc: str = "decode images") -> dict:
        """Decode and store every image not cached yet; returns ``{"decoded", "reused",
        "seconds"}``. Raises :class:`ManifestError` (from ``read_image``) naming a bad file."""
        keys = self.keys(shas)
        idx = [i for i, k in enumerate(keys) if k is not None]
        shard, _ = self.store.lookup([keys[i] for i in idx])
        todo: list[int] = []
        seen: set[str] = set()
        for i, s in zip(idx, shard, strict=True):
            if s < 0 and keys[i] not in seen:  # one decode per distinct image
                seen.add(keys[i])
                todo.append(i)
        t0 = time.perf_counter()
        w, h = self.size
        chunk = max(1, CHUNK_BYTES // (w * h * 3))

        def decode(i: int) -> np.ndarray:
            return resize(read_image(files[i]), self.size)

        with ThreadPoolExecutor(max(1, workers)) as ex:  # cv2 releases the GIL while decoding

            def decoded():  # (row, image) in order, a chunk's decodes in flight at a time
                for s in range(0, len(todo), chunk):
                    part = todo[s : s + chunk]
                    yield from zip(part, ex.map(decode, part), strict=True)

            rows: list[int] = []
            imgs: list[np.ndarray] = []
            # counted per image, so a progress line comes within an interval however large
            # a chunk is; stored a chunk at a time
            for i, img in progress(decoded(), total=len(todo), desc=desc, unit="img"):
                rows.append(i)
                imgs.append(img)
                if len(rows) == chunk:
                    self.store.add([keys[r] for r in rows], {"image": np.stack(imgs)})
                    rows, imgs = [], []
            if rows:
                self.store.add([keys[r] for r in rows], {"image": np.stack(imgs)})
        return {"decoded": len(todo), "reused": len(idx) - len(todo),
                "seconds": time.perf_counter() - t0}

    def images(self, shas: Sequence) -> CachedImages:
        """The cached images of these hashes, by position."""
        return CachedImages(self.store, self.keys(shas))


def attach_image_cache(store: ImageStore, root: str | Path, *, workers: int = 1,
                       desc: str = "decode images") -> dict:
    """Fill the cache with ``store``'s images and make ``store`` read them from it.

    Returns the fill's stats (see :meth:`ImageCache.fill`).
    """
    data = store.data
    cache = ImageCache(root, store.size)
    shas = list(data.table["sha256"])
    files = [data.image_file(i) for i in range(len(data))]
    stats = cache.fill(files, shas, workers=workers, desc=desc)
    store.attach(cache.images(shas))
    stats["cache_dir"] = str(cache.dir)
    return stats


__all__ = ["ARRAYS", "RESIZE_METHOD", "CachedImages", "ImageCache", "attach_image_cache",
           "cache_key", "item_key"]
