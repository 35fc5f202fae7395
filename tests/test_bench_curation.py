"""benchmarks/bench_curation.py: the simulated reviewer, its corrections through ``apply``, the
membership check and the paired interval, on tiny data (no training)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from benchmark_module import load_benchmark
from test_apply import make_dataset

from bddoia_tools.apply import apply_corrections
from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, N_LABELS
from bddoia_tools.oia_format import read_dataset
from bddoia_tools.schema import SPLITS

CODES = DEFAULT_LABEL_MAP.codes


@pytest.fixture(scope="module")
def bc():
    return load_benchmark("bench_curation")


def test_top_k_is_exactly_the_highest_scores(bc):
    score = np.array([0.1, 0.9, 0.5, 0.9, 0.0, 0.7, 0.3, 0.2, 0.8, 0.4])
    assert bc.top_k(score, 0.3).tolist() == [1, 3, 8]  # k = 3; the tie in row order
    assert bc.top_k(score, 0.04).tolist() == []  # round(0.4) = 0
    assert bc.top_k(score, 0.29).tolist() == [1, 3, 8]  # round(2.9) = 3
    assert len(bc.top_k(np.zeros(1121), 0.02)) == 22
    assert bc.top_k(score, 1.0).tolist() == [1, 3, 8, 5, 2, 9, 6, 7, 0, 4]


def _toy(n: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    g = np.random.default_rng(0)
    names = np.array([f"train{i:04d}.png" for i in range(n)], dtype=object)
    released = np.array(["train"] * n, dtype=object)
    y = g.integers(0, 2, (n, N_LABELS)).astype(np.int8)
    truth = y.copy()
    truth[1, 2] ^= 1  # row 1: one action wrong
    truth[3, [N_ACTIONS, N_ACTIONS + 5]] ^= 1  # row 3: two explanations wrong
    truth[5, 0] ^= 1  # row 5: wrong, but nobody looks at it
    return names, released, y, truth


def test_reviewer_fixes_only_the_wrong_images_it_looks_at_with_the_true_labels(bc):
    names, released, y, truth = _toy()
    rows = bc.reviewer_corrections(np.array([0, 1, 2, 3]), names, released, y, truth)
    got = sorted((r["file_name"], r["label"], r["value"]) for r in rows)
    assert got == sorted([
        ("train0001.png", CODES[2], int(truth[1, 2])),
        ("train0003.png", CODES[N_ACTIONS], int(truth[3, N_ACTIONS])),
        ("train0003.png", CODES[N_ACTIONS + 5], int(truth[3, N_ACTIONS + 5])),
    ])
    assert all(r["split"] == "train" for r in rows)
    assert bc.reviewer_corrections(np.array([0, 2, 4]), names, released, y, truth) == []


def test_true_labels_take_the_planted_clean_labels_by_file_name(bc):
    names, _released, y, truth = _toy()
    planted = {("val", "train0001.png"): {"clean": truth[1].tolist()},  # resplit: other split
               ("train", "elsewhere.png"): {"clean": [0] * N_LABELS}}
    got = bc.true_labels(names, y, planted)
    want = y.copy()
    want[1] = truth[1]
    np.testing.assert_array_equal(got, want)


def test_corrections_file_is_accepted_by_apply_and_changes_exactly_those_labels(bc, tmp_path):
    root = make_dataset(tmp_path / "ds")
    before = {r.key: r for r in read_dataset(root).records}
    train = sorted(k for k in before if k[0] == "train")[:4]
    names = np.array([f for _s, f in train], dtype=object)
    released = np.array([s for s, _f in train], dtype=object)
    y = np.array([before[k].actions + before[k].reasons for k in train], np.int8)
    truth = y.copy()
    truth[0, 1] ^= 1
    truth[2, [0, N_ACTIONS + 3]] ^= 1
    rows = bc.reviewer_corrections(np.arange(4), names, released, y, truth)
    corr = bc.write_corrections(tmp_path / "corrections.parquet", rows)
    apply_corrections(root, corr, tmp_path / "fixed")
    after = {r.key: r for r in read_dataset(tmp_path / "fixed").records}
    assert set(after) == set(before)
    for k, r in before.items():
        labels = after[k].actions + after[k].reasons
        want = truth[train.index(k)].tolist() if k in train else r.actions + r.reasons
        assert labels == want, k
    # the empty file of the "none" arm is accepted and changes nothing
    apply_corrections(root, bc.write_corrections(tmp_path / "none.parquet", []),
                      tmp_path / "none")
    assert {r.key: r.actions + r.reasons for r in read_dataset(tmp_path / "none").records} == \
        {k: r.actions + r.reasons for k, r in before.items()}


def test_membership_check_raises_on_any_moved_image(bc):
    same = {"train": {"a", "b"}, "val": {"c"}, "test": {"d"}}
    bc.check_membership(same, {k: set(v) for k, v in same.items()})
    moved = {"train": {"a"}, "val": {"c", "b"}, "test": {"d"}}
    with pytest.raises(bc.MembershipError, match=r"train: 1 images left, 0 arrived"):
        bc.check_membership(same, moved)
    swapped = {"train": {"a", "d"}, "val": {"c"}, "test": {"b"}}  # same sizes
    with pytest.raises(bc.MembershipError, match=r"test: 1 images left, 1 arrived"):
        bc.check_membership(same, swapped)
    with pytest.raises(bc.MembershipError, match=r"test: 1 images left"):
        bc.check_membership(same, {"train": {"a", "b"}, "val": {"c"}, "test": set()})
    assert issubclass(bc.MembershipError, bc.BddoiaError)


def test_matched_splits_keep_the_assignment_and_take_the_corrected_labels(bc, tmp_path):
    from bddoia_tools.splits import SPLIT_SCHEMA
    from bddoia_tools.tables import write_parquet

    before = tmp_path / "splits"
    before.mkdir()
    rows = {"train": [("val", "x.png"), ("train", "y.png")], "val": [("train", "z.png")],
            "test": [("test", "w.png")]}
    for s, keys in rows.items():
        df = pd.DataFrame({c: [None] * len(keys) for c in SPLIT_SCHEMA.names})
        df["split"] = s
        df["original_split"] = [k[0] for k in keys]
        df["file_name"] = [k[1] for k in keys]
        df["actions"] = [[0] * N_ACTIONS for _ in keys]
        df["reasons"] = [[0] * (N_LABELS - N_ACTIONS) for _ in keys]
        df["weight"] = np.float32(1)
        write_parquet(before / f"{s}.parquet", df, schema=SPLIT_SCHEMA)
    manifest = pd.DataFrame({
        # a second val/x.png record (a duplicate entry) that clean did not keep
        "split": ["val", "train", "train", "test", "val"],
        "file_name": ["x.png", "y.png", "z.png", "w.png", "x.png"],
        "keep": [True, True, True, True, False],
        "actions": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 1, 1, 1]],
        "reasons": [[0] * 21] * 5})
    manifest.to_parquet(tmp_path / "manifest.parquet")
    out = bc.matched_splits(before, tmp_path / "manifest.parquet", tmp_path / "matched")
    assert bc.split_members(out) == bc.split_members(before)
    t = pd.read_parquet(out / "train.parquet")
    assert [list(a) for a in t["actions"]] == [[1, 0, 0, 0], [0, 1, 0, 0]]
    assert [list(a) for a in pd.read_parquet(out / "val.parquet")["actions"]] == [[0, 0, 1, 0]]
    assert set(SPLITS) == {p.stem for p in out.glob("*.parquet")}


def test_paired_diff_resamples_both_arms_alike(bc):
    g = np.random.default_rng(1)
    y = g.integers(0, 2, (200, N_LABELS)).astype(np.int8)
    p_good = np.clip(y + g.normal(0, 0.3, y.shape), 0, 1)
    p_bad = np.clip(y + g.normal(0, 0.6, y.shape), 0, 1)
    pt, lo, hi = bc.paired_diff([(y, p_good, p_good)], "action_F1all", reps=50)
    assert (pt, lo, hi) == (0.0, 0.0, 0.0)  # one resample for both arms: no spread at all
    pt, lo, hi = bc.paired_diff([(y, p_good, p_bad), (y, p_good, p_bad)], "mean_label_F1",
                                reps=200)
    assert 0 < lo < pt < hi
    assert pt == pytest.approx(bc.mean_label_f1(y, p_good) - bc.mean_label_f1(y, p_bad))


def test_action_f1all_is_the_metrics_module_s(bc):
    from bddoia_tools.pipelines.metrics import classification_table

    g = np.random.default_rng(2)
    y = g.integers(0, 2, (50, N_LABELS)).astype(np.int8)
    p = g.random((50, N_LABELS))
    t = classification_table(y, p)
    m = bc.test_metrics(y, p)
    assert m["action_F1all"] == pytest.approx(t["action_F1all"])
    assert m["mean_label_F1"] == pytest.approx(np.mean([t[f"F1_{c}"] for c in CODES]))


def test_jobs_run_the_bounds_of_every_seed_first(bc):
    j = bc.jobs(["annotator"], [0, 1], [0.02, 0.1])
    assert j[:4] == [("annotator", 0, "none", None), ("annotator", 1, "none", None),
                     ("annotator", 0, "oracle", None), ("annotator", 1, "oracle", None)]
    assert j[4] == ("annotator", 0, "fused", 0.1)
    assert len(j) == 4 + 2 * 2 * len(bc.RANKINGS)
    assert len({bc.job_key(*x) for x in j}) == len(j)
