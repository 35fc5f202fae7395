"""The bounded pHash index (bddoia_tools/phash_index.py) against a plain-Python reading of its
documented rule, pair for pair, on crowded buckets; and the exact index and its helpers on small
hand-made inputs."""

from __future__ import annotations

from bisect import bisect_left

import numpy as np
import pytest

from bddoia_tools.phash_index import (
    bit_permutations,
    bounded_candidate_pairs,
    candidate_pairs,
    chunk_plan,
    permute_bits,
    rank_in_runs,
    unique_ints,
)


def reference_bounded(h, radius, max_per_image, key_bits, n_perms, bucket_cap, seed,
                      exact_factor):
    """bounded_candidate_pairs' documented rule, one probe at a time: per bit order and chunk,
    the hashes sorted by the rotated hash (ties by index); each image probes its chunk value
    (cap ``exact_factor * bucket_cap``) and its one-bit flips (cap ``bucket_cap``); a bucket
    over the cap is read over ``cap`` entries starting ``cap // 2`` before the query's own
    place in it, kept inside the bucket. Pairs read within ``radius``, each image keeping its
    ``max_per_image`` closest (distance, then index); a pair stays when either keeps it."""
    n, shift = len(h), 64 - key_bits
    low = (1 << shift) - 1
    hs = [int(x) for x in h]
    read: list[dict[int, int]] = [{} for _ in range(n)]
    for perm in bit_permutations(n_perms, seed):
        for c in range(64 // key_bits):
            v = [int(x) for x in permute_bits(h, np.roll(perm, -c * key_bits))]
            order = sorted(range(n), key=lambda i, v=v: (v[i], i))
            sv = [v[i] for i in order]
            buckets: dict[int, list[int]] = {}
            for k, i in enumerate(order):
                buckets.setdefault(v[i] >> shift, []).append(k)
            for q in range(n):
                own = v[q] >> shift
                for key, cap in [(own, bucket_cap * exact_factor)] + [
                        (own ^ (1 << b), bucket_cap) for b in range(key_bits)]:
                    where = buckets.get(key)
                    if not where:
                        continue
                    s0, c0 = where[0], len(where)
                    if c0 > cap:
                        at = bisect_left(sv, (key << shift) | (v[q] & low))
                        s0, c0 = min(max(at - cap // 2, s0), s0 + c0 - cap), cap
                    for k in range(s0, s0 + c0):
                        p = order[k]
                        d = bin(hs[q] ^ hs[p]).count("1")
                        if p != q and d <= radius:
                            read[q][p] = d
    pairs = set()
    for q in range(n):
        partners = sorted(read[q].items(), key=lambda t: (t[1], t[0]))
        if max_per_image > 0:
            partners = partners[:max_per_image]
        pairs |= {(min(p, q), max(p, q)) for p, _ in partners}
    return sorted(pairs)


def clusters(seed: int, n_clusters: int, size: int, flips: int) -> np.ndarray:
    """``n_clusters`` random scene hashes, each with ``size`` frames ``1..flips`` bits away."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_clusters):
        base = int(rng.integers(0, 2**63)) << 1
        for _ in range(size):
            bits = rng.choice(63, int(rng.integers(1, flips + 1)), replace=False)
            out.append(base ^ sum(1 << int(b) for b in bits))
    return np.array(out, dtype=np.uint64)


def pairs_of(result) -> list[tuple[int, int]]:
    i, j, d = result
    assert i.dtype == j.dtype == d.dtype == np.int64
    return list(zip(i.tolist(), j.tolist(), strict=True))


@pytest.mark.parametrize("max_per_image", [0, 5])
def test_bounded_index_equals_its_rule_on_crowded_buckets(max_per_image):
    h = clusters(3, 4, 45, 4)  # 4 buckets of ~45 look-alike frames per table
    got = bounded_candidate_pairs(h, 6, max_per_image)  # documented defaults
    want = reference_bounded(h, 6, max_per_image, key_bits=16, n_perms=4, bucket_cap=8, seed=0,
                             exact_factor=4)
    assert pairs_of(got) == want
    assert len(want) < 4 * 45 * 44 // 2  # the caps bite: not every pair within 6 bits
    d = got[2]
    assert d.tolist() == [bin(int(h[a]) ^ int(h[b])).count("1") for a, b in want]


def test_bounded_index_with_small_caps_and_wide_keys_equals_its_rule():
    h = clusters(5, 3, 30, 3)
    # direct / sorted lookup; 13 bits: 4 chunks, 12 bits left over
    for key_bits, cap, factor, seed in ((16, 2, 3, 1), (21, 3, 2, 2), (13, 2, 2, 3)):
        got = bounded_candidate_pairs(h, 5, 3, key_bits=key_bits, n_perms=2, bucket_cap=cap,
                                      seed=seed, exact_factor=factor, block=37)
        assert pairs_of(got) == reference_bounded(h, 5, 3, key_bits, 2, cap, seed, factor)


def test_bounded_index_edges():
    empty = bounded_candidate_pairs(np.array([7], dtype=np.uint64), 16)
    assert [a.tolist() for a in empty] == [[], [], []]
    assert all(a.dtype == np.int64 for a in empty)
    far = bounded_candidate_pairs(np.array([0, 2**64 - 1], dtype=np.uint64), 16)
    assert [a.tolist() for a in far] == [[], [], []]
    two = bounded_candidate_pairs(np.array([5, 4], dtype=np.uint64), 0)  # 1 bit apart, radius 0
    assert [a.tolist() for a in two] == [[], [], []]
    got = bounded_candidate_pairs(np.array([5, 4, 5], dtype=np.uint64), 0)
    assert [a.tolist() for a in got] == [[0], [2], [0]]
    # two all-ones hashes lie in the last bucket of every table (the sorted lookup's edge)
    h = np.r_[np.array([2**64 - 1] * 2, dtype=np.uint64), clusters(9, 2, 10, 3)]
    i, j, _ = bounded_candidate_pairs(h, 3, key_bits=21, n_perms=1)
    assert (i[0], j[0]) == (0, 1)


def test_bounded_index_documented_defaults():
    """16-bit keys, 4 bit orders of seed 0, caps 8 and 4 x 8: on buckets this crowded each one
    changes which pairs are read."""
    h = clusters(2, 2, 100, 5)
    default = pairs_of(bounded_candidate_pairs(h, 10))
    assert default == pairs_of(bounded_candidate_pairs(h, 10, key_bits=16, n_perms=4,
                                                       bucket_cap=8, seed=0, exact_factor=4))
    for other in ({"seed": 1}, {"exact_factor": 5}, {"bucket_cap": 9}, {"n_perms": 5},
                  {"key_bits": 15}):
        assert default != pairs_of(bounded_candidate_pairs(h, 10, **other)), other


def test_exact_index_edges_and_helpers():
    h = np.array([0b1111, 0b0111, 0b0011, 0b1111, 2**63], dtype=np.uint64)
    i, j, d = candidate_pairs(h, 1)
    assert (i.tolist(), j.tolist(), d.tolist()) == ([0, 0, 1, 1], [1, 3, 2, 3], [1, 0, 1, 1])
    # each image's closest, then lowest index: 0 -> 3, 1 -> 0 (of 0, 2, 3), 2 -> 1, 3 -> 0
    i, j, d = candidate_pairs(h, 2, max_per_image=1)
    assert (i.tolist(), j.tolist(), d.tolist()) == ([0, 0, 1], [1, 3, 2], [1, 0, 1])
    one = candidate_pairs(h[:1], 4)
    assert [a.tolist() for a in one] == [[], [], []] and one[0].dtype == np.int64
    none = candidate_pairs(np.array([0, 2**64 - 1], dtype=np.uint64), 3)
    assert [a.tolist() for a in none] == [[], [], []] and none[2].dtype == np.int64
    assert chunk_plan(100, 0) == [16, 16, 16, 16]
    assert sum(chunk_plan(25_000, 16)) == 64
    assert unique_ints(np.array([3, 1, 3, 2, 1])).tolist() == [1, 2, 3]
    assert unique_ints(np.array([], dtype=np.int64)).tolist() == []
    assert rank_in_runs(np.array([4, 4, 4, 7, 9, 9])).tolist() == [0, 1, 2, 0, 0, 1]
    perms = bit_permutations(3, seed=5)
    assert len(perms) == 3 and all(p[-1] == 63 and sorted(p) == list(range(64)) for p in perms)
    assert not np.array_equal(perms[0], perms[1])
    assert all(np.array_equal(a, b) for a, b in zip(perms, bit_permutations(3, 5), strict=True))
    assert not np.array_equal(bit_permutations(1, 0)[0], bit_permutations(1, 1)[0])
