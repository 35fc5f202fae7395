"""Exact values for the near-duplicate stages (bddoia_tools/near_dup.py) that the end-to-end tests
reach only with default settings or through a process pool: a pool task scored in-process, the
rank test's threads and their errors, every stage reading the configuration it is given, the
thresholds inclusive, and the per-image cap against a plain reading of its rule."""

from __future__ import annotations

import numpy as np
import pytest

from bddoia_tools.near_dup import (
    NearDupConfig,
    _chunk_task,
    _score_pairs,
    _verify_chunk,
    cap_per_image,
    coarse_distances,
    coarse_signatures,
    find_near_duplicates,
    pair_score,
    prefilter,
    shortlist,
)


def thumb(seed: int, shape=(54, 96)) -> np.ndarray:
    """A grey thumbnail: smooth gradients plus a few dark boxes (lane-like content)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]]
    img = 90 + 60 * np.sin(x / (6 + seed % 5)) + 40 * np.cos(y / (4 + seed % 3))
    for _ in range(4):
        r, c = int(rng.integers(0, shape[0] - 10)), int(rng.integers(0, shape[1] - 14))
        img[r : r + 10, c : c + 14] = rng.integers(0, 60)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_a_pool_task_scores_like_the_serial_loop():
    thumbs = [thumb(k) for k in range(5)]
    pairs = [(0, 1, True), (0, 3, False), (2, 4, True), (4, 2, False)]
    cfg = NearDupConfig(block=4, margin=2)
    want = _score_pairs(thumbs, pairs, cfg, 0.5)
    assert want == [pair_score(thumbs[i], thumbs[j], cfg, 0.5, z) for i, j, z in pairs]
    images, local, shape, cfg2, stop = task = _chunk_task(thumbs, pairs, (54, 96), cfg, 0.5)
    assert len(images) == 5 and local == [(0, 1, True), (0, 2, False), (3, 4, True),
                                          (4, 3, False)]
    assert (shape, cfg2, stop) == ((54, 96), cfg, 0.5)
    assert _verify_chunk(task) == want
    assert _score_pairs(thumbs, pairs, cfg, None) != want  # stop_below is passed on


def test_coarse_distances_threads_equal_one_thread_and_reraise():
    rng = np.random.default_rng(0)
    sig = coarse_signatures([rng.integers(0, 256, (54, 96), dtype=np.uint8) for _ in range(9)])
    ii = rng.integers(0, 9, 23)
    jj = rng.integers(0, 9, 23)
    one = coarse_distances(sig, ii, jj)
    n = sig.shape[1]
    ranks = np.rint(sig * n).astype(np.int64)
    want = np.abs(ranks[ii] - ranks[jj]).sum(axis=1) / (n * n)
    assert one.dtype == np.float64 and one.tolist() == want.tolist()
    for workers in (2, 3, 0):
        assert coarse_distances(sig, ii, jj, batch=4, workers=workers).tolist() == one.tolist()
    bad = ii.copy()
    bad[10] = 99
    with pytest.raises(IndexError, match="index 99 is out of bounds"):
        coarse_distances(sig, bad, jj, batch=4, workers=3)


def test_coarse_signatures_shrink_by_area_then_rank():
    import cv2

    t = thumb(3)
    cfg = NearDupConfig(coarse_size=(12, 7))
    small = cv2.resize(t, (12, 7), interpolation=cv2.INTER_AREA).ravel()
    ranks = np.empty(84, dtype=np.int64)
    ranks[np.argsort(small, kind="stable")] = np.arange(84)
    assert coarse_signatures([t], cfg)[0].tolist() == (ranks / 84).astype(np.float32).tolist()


def _stage_input():
    """Images 0 and 1 identical; 2 is 0 shifted by two pixels; 3 another scene. Candidate
    pairs: the three among 0, 1, 2 and one unrelated pair."""
    a = thumb(1)
    imgs = [a, a.copy(), np.roll(a, 2, axis=1), thumb(7)]
    ii = np.array([0, 0, 1, 0])
    jj = np.array([1, 2, 2, 3])
    d = np.array([0, 3, 3, 20])
    return imgs, ii, jj, d


def test_prefilter_and_shortlist_read_their_configuration():
    imgs, ii, jj, d = _stage_input()
    cfg = NearDupConfig(coarse_size=(10, 6), max_verify_per_image=1)
    cd = coarse_distances(coarse_signatures(imgs, cfg), ii, jj)
    assert cd[0] == 0.0 and cd[3] > cd[1] > 0.0
    default_cd = coarse_distances(coarse_signatures(imgs), ii, jj)
    assert cd[1] != default_cd[1]  # the coarse size matters
    # the threshold is inclusive: exactly pair 1's distance keeps pairs 0-2
    at = NearDupConfig(coarse_size=(10, 6), coarse_threshold=float(cd[1]))
    kept = prefilter(imgs, ii, jj, d, at)
    assert [x.tolist() for x in kept] == [[0, 0, 1], [1, 2, 2], [0, 3, 3]]
    s = shortlist(imgs, ii, jj, d, NearDupConfig(coarse_size=(10, 6),
                                                 coarse_threshold=float(cd[1]),
                                                 max_verify_per_image=1))
    # image 0 keeps its closest (pair 0), image 2 its closest (pair 1 or 2: pair 1 first)
    assert [x.tolist() for x in s[:3]] == [[0, 0], [1, 2], [0, 3]]
    assert s[3].tolist() == [cd[0], cd[1]]
    one = prefilter(imgs, ii[3:], jj[3:], d[3:], cfg)  # one pair, rejected
    assert [x.tolist() for x in one] == [[], [], []]
    one = shortlist(imgs, ii[3:], jj[3:], d[3:], cfg)
    assert [x.tolist() for x in one] == [[], [], [], []]
    empty = shortlist(imgs, ii[:0], jj[:0], d[:0], cfg)
    assert empty[3].shape == (0,)


def test_find_near_duplicates_reads_its_configuration():
    imgs, _, _, _ = _stage_input()
    base = np.uint64(0x1234_5678_9ABC_DEF0)
    hashes = np.array([base, base ^ np.uint64(0b11111), base ^ np.uint64(0b1), ~base],
                      dtype=np.uint64)  # 0-1: 5 bits, 0-2: 1 bit, 1-2: 4 bits
    found = find_near_duplicates(hashes, imgs)
    assert found[0].tolist() == [0, 0, 1] and found[1].tolist() == [1, 2, 2]
    assert found[2].tolist() == [5, 1, 4] and found[3][0] == 0.0
    # the radius, the coarse threshold and the block threshold come from cfg
    near = find_near_duplicates(hashes, imgs, NearDupConfig(hamming_radius=1))
    assert [x.tolist() for x in near[:3]] == [[0], [2], [1]]
    assert [len(x) for x in find_near_duplicates(hashes, imgs, NearDupConfig(
        coarse_threshold=-1.0))] == [0, 0, 0, 0]
    exact = find_near_duplicates(hashes, imgs, NearDupConfig(block_threshold=0.0))
    assert exact[0].tolist() == [0] and exact[1].tolist() == [1]  # the identical pair: score 0
    # the scores are pair_score's under cfg (block and zoom search as configured)
    cfg = NearDupConfig(block=4, zoom_coarse_max=-1.0, block_threshold=10.0)
    got = find_near_duplicates(hashes, imgs, cfg)
    assert got[3].tolist() == [pair_score(imgs[i], imgs[j], cfg, zoom=False)
                               for i, j in zip(got[0], got[1], strict=True)]


def _cap_reference(ii, jj, key, k):
    """Each image's ``k`` pairs of smallest key (equal keys: earlier pair first)."""
    keep = np.zeros(len(ii), dtype=bool)
    for e in set(ii.tolist()) | set(jj.tolist()):
        mine = [p for p in range(len(ii)) if e in (ii[p], jj[p])]
        for p in sorted(mine, key=lambda p: (key[p], p))[:k]:
            keep[p] = True
    return keep


def test_cap_per_image_equals_its_rule():
    rng = np.random.default_rng(2)
    for trial in range(60):
        m = int(rng.integers(1, 20))
        ii = rng.integers(0, 6, m)
        jj = (ii + rng.integers(1, 6, m)) % 7
        if trial % 3 == 0:
            key = rng.integers(0, 4, m)  # small non-negative ints: the ranks themselves
        elif trial % 3 == 1:
            key = np.round(rng.random(m), 1)  # floats with ties: dense ranks
        else:
            key = rng.integers(-3, 3, m)  # negative ints: dense ranks
        k = int(rng.integers(1, 4))
        assert cap_per_image(ii, jj, key, k).tolist() == _cap_reference(ii, jj, key, k).tolist()
    # image ids and keys too wide to pack in 63 bits take the lexsort path
    ii = np.array([2**40, 2**40, 5, 5, 2**40])
    jj = np.array([7, 8, 7, 8, 5])
    key = np.array([2**20, 3, 9, 2**20, 3])
    assert cap_per_image(ii, jj, key, 1).tolist() == _cap_reference(ii, jj, key, 1).tolist()
    all_kept = cap_per_image(ii, jj, key, 0)
    assert all_kept.dtype == bool and all_kept.tolist() == [True] * 5


def test_find_candidates_passes_every_index_setting():
    from bddoia_tools.near_dup import bounded_candidate_pairs, find_candidates

    rng = np.random.default_rng(4)
    base = int(rng.integers(0, 2**63)) << 1
    h = np.array([base ^ sum(1 << int(b) for b in rng.choice(63, 3, replace=False))
                  for _ in range(120)], dtype=np.uint64)  # one crowded bucket per table
    cfg = NearDupConfig(hamming_radius=5, max_candidates_per_image=3, key_bits=13, n_perms=2,
                        bucket_cap=2)
    got = find_candidates(h, cfg)
    want = bounded_candidate_pairs(h, 5, 3, 13, 2, 2)
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    assert not np.array_equal(got[0], bounded_candidate_pairs(h, 5, 3, 13, 2, 8)[0])


def test_find_near_duplicates_searches_zoom_up_to_the_coarse_limit():
    import cv2

    a = thumb(1)
    h, w = a.shape
    zoom = np.array([[1.03, 0, -0.03 * (w - 1) / 2], [0, 1.03, -0.03 * (h - 1) / 2]], np.float32)
    imgs = [a, cv2.warpAffine(a, zoom, (w, h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT)]
    hashes = np.array([0x1234_5678_9ABC_DEF0, 0x1234_5678_9ABC_DEF3], dtype=np.uint64)
    cd = float(coarse_distances(coarse_signatures(imgs), np.array([0]), np.array([1]))[0])
    zoomed, flat = pair_score(*imgs), pair_score(*imgs, zoom=False)
    assert zoomed < 0.1 < 0.3 < flat  # the zoom search finds the 3 % zoom
    # the limit is inclusive: at cd the pair is zoom-searched, just below it is not
    assert find_near_duplicates(hashes, imgs, NearDupConfig(zoom_coarse_max=cd))[3].tolist() == \
        [zoomed]
    below = NearDupConfig(zoom_coarse_max=float(np.nextafter(cd, 0)))
    assert find_near_duplicates(hashes, imgs, below)[3].tolist() == [flat]


def test_coarse_distances_of_wide_signatures_do_not_overflow():
    rng = np.random.default_rng(6)
    for first, second in ((rng.permutation(40_000), rng.permutation(40_000)),
                          (np.arange(70_000), np.arange(70_000)[::-1])):  # sum n**2 / 2 > 2**31
        n = len(first)
        ranks = np.stack([first, second])
        sig = (ranks / n).astype(np.float32)
        want = np.abs(ranks[0].astype(np.int64) - ranks[1]).sum() / float(n * n)
        got = coarse_distances(sig, np.array([0]), np.array([1]))
        assert got.tolist() == [want]


def test_coarse_distances_with_more_workers_than_batches():
    rng = np.random.default_rng(0)
    sig = coarse_signatures([rng.integers(0, 256, (54, 96), dtype=np.uint8) for _ in range(4)])
    ii, jj = np.array([0, 1, 2, 3, 0]), np.array([1, 2, 3, 0, 2])
    assert coarse_distances(sig, ii, jj, batch=2, workers=8).tolist() == \
        coarse_distances(sig, ii, jj).tolist()
