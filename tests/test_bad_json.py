"""Bad-input corpus for the annotation reader (issue 8): every case is a manifest code, never a
crash or a lost record. Files are built in tmp_path from the cases below."""

from __future__ import annotations

import json
import time

import pytest

from bddoia_tools.errors import AnnotationError
from bddoia_tools.oia_format import read_dataset

R = [0] * 20 + [1]


def write(tmp_path, images, annotations, reasons, raw_actions: str | None = None):
    d = tmp_path / "ds"
    (d / "data").mkdir(parents=True, exist_ok=True)
    (d / "train_25k_images_actions.json").write_text(
        raw_actions if raw_actions is not None
        else json.dumps({"images": images, "annotations": annotations}))
    (d / "train_25k_images_reasons.json").write_text(json.dumps(reasons))
    return d


def one(tmp_path, image, category, reason=R, name="x.jpg"):
    d = write(tmp_path, [image], [{"id": 0, "category": category}],
              [{"reason": reason, "file_name": name}])
    recs = read_dataset(d).records
    return recs


@pytest.mark.parametrize(
    ("category", "detail"),
    [
        ([1, 0, 0], "has 3 entries, expected 4 or 5"),
        ([1, 0, 0, 0, 0, 0], "has 6 entries"),
        ([2, 0, 0, 0], "category[0] is 2"),
        ([-1, 0, 0, 0], "category[0] is -1"),
        (["1", 0, 0, 0], "category[0] is '1'"),
        ([True, 0, 0, 0], "category[0] is True"),
        ([None, 0, 0, 0], "category[0] is None"),
        ("1000", "category is a string"),
        (None, "category is null"),
    ],
)
def test_bad_category_is_invalid_annotation(tmp_path, category, detail):
    (rec,) = one(tmp_path, {"id": 0, "file_name": "x.jpg"}, category)
    assert rec.issues == ["invalid_annotation"] and detail in rec.details[0]
    assert rec.actions is None


def test_nan_and_infinity(tmp_path):
    raw = ('{"images": [{"id": 0, "file_name": "x.jpg"}, {"id": 1, "file_name": "y.jpg"}],'
           ' "annotations": [{"id": 0, "category": [NaN, 0, 0, 0]},'
           ' {"id": 1, "category": [Infinity, 0, 0, 0]}]}')
    d = write(tmp_path, None, None, [{"reason": R, "file_name": "x.jpg"},
                                     {"reason": R, "file_name": "y.jpg"}], raw_actions=raw)
    recs = read_dataset(d).records
    assert [r.issues for r in recs] == [["invalid_annotation"], ["invalid_annotation"]]
    assert "nan" in recs[0].details[0] and "inf" in recs[1].details[0]


@pytest.mark.parametrize(
    ("image", "detail"),
    [
        ({"file_name": "x.jpg"}, "bad image id None"),
        ({"id": -3, "file_name": "x.jpg"}, "bad image id -3"),
        ({"id": 1.5, "file_name": "x.jpg"}, "bad image id 1.5"),
        ({"id": 0}, "file_name None"),
        ({"id": 0, "file_name": 7}, "file_name 7"),
        ("x.jpg", "image entry is a string"),
    ],
)
def test_bad_image_entries_keep_a_record(tmp_path, image, detail):
    recs = one(tmp_path, image, [1, 0, 0, 0])
    assert any(detail in d for r in recs for d in r.details)
    assert any(":images[0]" in r.source for r in recs)  # the image entry is a record


def test_wrong_reason_types(tmp_path):
    (rec,) = one(tmp_path, {"id": 0, "file_name": "x.jpg"}, [1, 0, 0, 0], reason=[0.5] * 21)
    assert rec.issues == ["invalid_annotation"] and "reason[0] is 0.5" in rec.details[0]


def test_duplicate_ids_and_names(tmp_path):
    images = [{"id": 0, "file_name": "a.jpg"}, {"id": 0, "file_name": "b.jpg"},
              {"id": 1, "file_name": "c.jpg"}, {"id": 2, "file_name": "c.jpg"}]
    anns = [{"id": 0, "category": [1, 0, 0, 0]}, {"id": 1, "category": [1, 0, 0, 0]},
            {"id": 2, "category": [0, 1, 0, 0]}]
    reasons = [{"reason": R, "file_name": n} for n in ("a.jpg", "b.jpg", "c.jpg")]
    recs = read_dataset(write(tmp_path, images, anns, reasons)).records
    assert [(r.file_name, r.issues) for r in recs] == [
        ("a.jpg", ["invalid_annotation"]),  # id 0 used twice: ambiguous join
        ("b.jpg", ["invalid_annotation"]),
        ("c.jpg", []),
        ("c.jpg", ["duplicate_record"]),
    ]


def test_duplicate_and_conflicting_reason_rows(tmp_path):
    images = [{"id": 0, "file_name": "a.jpg"}, {"id": 1, "file_name": "b.jpg"}]
    anns = [{"id": 0, "category": [1, 0, 0, 0]}, {"id": 1, "category": [1, 0, 0, 0]}]
    other = [1] + [0] * 20
    reasons = [{"reason": R, "file_name": "a.jpg"}, {"reason": R, "file_name": "a.jpg"},
               {"reason": R, "file_name": "b.jpg"}, {"reason": other, "file_name": "b.jpg"}]
    recs = read_dataset(write(tmp_path, images, anns, reasons)).records
    assert [(r.file_name, r.issues) for r in recs] == [
        ("a.jpg", []),
        ("b.jpg", ["invalid_annotation"]),  # two reason rows disagree
        ("a.jpg", ["duplicate_record"]),  # the second reason row is its own record
        ("b.jpg", ["duplicate_record"]),
    ]


def test_unicode_names(tmp_path):
    (rec,) = one(tmp_path, {"id": 0, "file_name": "straße_ü.jpg"}, [1, 0, 0, 0], name="straße_ü.jpg")
    assert rec.issues == [] and rec.source_video_id == "straße_ü.jpg"[:-4]


def test_not_utf8(tmp_path):
    d = write(tmp_path, [], [], [])
    (d / "train_25k_images_actions.json").write_bytes(b'{"images": [\xff]}')
    with pytest.raises(AnnotationError, match="not UTF-8"):
        read_dataset(d)


def test_missing_top_level_key(tmp_path):
    d = write(tmp_path, None, None, [], raw_actions='{"images": []}')
    with pytest.raises(AnnotationError, match=r"at \$ expected key 'annotations'"):
        read_dataset(d)


def test_very_large_list_is_linear(tmp_path):
    n = 100_000
    images = [{"id": i, "file_name": f"{i:08x}-00000000.jpg"} for i in range(n)]
    anns = [{"id": i, "category": [1, 0, 0, 0, 0]} for i in range(n)]
    reasons = [{"reason": R, "file_name": im["file_name"]} for im in reversed(images)]
    d = write(tmp_path, images, anns, reasons)
    t = time.perf_counter()
    recs = read_dataset(d).records
    assert len(recs) == n and not any(r.issues for r in recs)
    assert time.perf_counter() - t < 30  # generous: a quadratic join would take minutes
