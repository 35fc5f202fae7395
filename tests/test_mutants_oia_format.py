"""The released-format reader and writer, every branch held to its exact result.

Each test plants one kind of defect in a small actions/reasons pair (built here, in
``tmp_path``) and asserts the records it reads — names, sources, ids, vectors, issue codes
and the exact ``details`` sentences — so a changed condition, constant or message is seen
(docs/MUTATION.md).
"""

from __future__ import annotations

import errno
import json
import os
import random
from pathlib import Path

import pytest

from bddoia_tools import oia_format
from bddoia_tools.errors import AnnotationError, LayoutError
from bddoia_tools.oia_format import (
    MAX_ID,
    POSITIONAL_NOTE,
    Dataset,
    Layout,
    Record,
    dup_keys,
    find_layout,
    positional_warnings,
    read_dataset,
    read_split,
    source_video_id,
    unsafe_path_reason,
    write_raw_split,
    write_split,
)
from bddoia_tools.outputs import write_marker
from bddoia_tools.schema import actions_file, reasons_file

A = actions_file("train")
R = reasons_file("train")
R0 = [0] * 21
R1 = [1] + [0] * 20


def state(r: Record) -> tuple:
    return (r.file_name, r.named, r.source, r.image_id, r.actions, r.reasons, r.confuse,
            r.category_len, r.issues, r.details)


def write(d: Path, images, anns, reasons, *, actions_text: str | None = None,
          reasons_text: str | None = None) -> tuple[Path, Path]:
    d.mkdir(parents=True, exist_ok=True)
    ap, rp = d / A, d / R
    ap.write_text(actions_text if actions_text is not None
                  else json.dumps({"images": images, "annotations": anns}), encoding="utf-8")
    rp.write_text(reasons_text if reasons_text is not None else json.dumps(reasons),
                  encoding="utf-8")
    return ap, rp


def read(d: Path, images, anns, reasons, **kw) -> list[Record]:
    ap, rp = write(d, images, anns, reasons, **kw)
    return read_split("train", ap, rp, d)


# ----------------------------------------------------------------------------- records


def test_source_video_id_strips_folder_extension_and_one_suffix():
    assert source_video_id("a\\b\\vid-1_12.jpg") == "vid-1"
    assert source_video_id("vid_a_3.png") == "vid_a"
    assert source_video_id("vid_3x.jpg") == "vid_3x"
    assert source_video_id("vid_.jpg") == "vid_"
    assert source_video_id("x_1.y_2.jpg") == "x_1.y"
    assert Record("train", "d/v_7.jpg").source_video_id == "v"


def test_record_flag_key_and_image_entry():
    r = Record("val", "a.jpg")
    r.flag(oia_format.Issue.CONFUSE, "one")
    r.flag("confuse", "two")
    r.flag("empty_actions", "three")
    assert r.issues == ["confuse", "empty_actions"]
    assert r.details == ["confuse: one", "confuse: two", "empty_actions: three"]
    assert r.key == ("val", "a.jpg")
    assert r.has_image_entry
    r.flag("orphan_reasons", "x")
    assert not r.has_image_entry
    u = Record.unnamed("test", "f.json:images[2]", image_id=5)
    assert (u.split, u.file_name, u.source, u.named, u.image_id, u.has_image_entry) == (
        "test", "<f.json:images[2]>", "f.json:images[2]", False, 5, False)


def test_layout_paths_and_dataset_input_files(tmp_path):
    lay = Layout(images_dir=tmp_path / "i", annotations_dir=tmp_path / "a")
    assert lay.actions_path("val") == tmp_path / "a" / "val_25k_images_actions.json"
    assert lay.reasons_path("val") == tmp_path / "a" / "val_25k_images_reasons.json"
    ds = Dataset(layout=lay, records=[], splits=("train", "test"))
    assert ds.input_files() == [tmp_path / "a" / A, tmp_path / "a" / R,
                                tmp_path / "a" / actions_file("test"),
                                tmp_path / "a" / reasons_file("test")]
    assert (ds.notices, ds.warnings) == ([], [])


# ----------------------------------------------------------------------------- layout


def test_find_layout_needs_root_or_both_folders(tmp_path):
    msg = "give a dataset ROOT, or both --images and --annotations"
    for kw in ({}, {"images_dir": tmp_path}, {"annotations_dir": tmp_path}):
        with pytest.raises(LayoutError) as e:
            find_layout(None, **kw)
        assert str(e.value) == msg
    (tmp_path / "i").mkdir()
    lay = find_layout(None, images_dir=tmp_path / "i", annotations_dir=tmp_path)
    assert lay == Layout(images_dir=tmp_path / "i", annotations_dir=tmp_path)


def test_find_layout_messages(tmp_path):
    with pytest.raises(LayoutError) as e:
        find_layout(tmp_path / "nope")
    assert str(e.value) == f"{tmp_path / 'nope'}: not a folder (expected the BDD-OIA dataset folder)"
    (tmp_path / "f").write_text("x")
    with pytest.raises(LayoutError, match="not a folder"):
        find_layout(tmp_path / "f")
    r = tmp_path / "r"
    r.mkdir()
    with pytest.raises(LayoutError) as e:
        find_layout(r)
    names = "train_25k_images_actions.json, val_25k_images_actions.json, test_25k_images_actions.json"
    assert str(e.value) == (f"{r}: no BDD-OIA annotation files ({names}) in {r}, {r / 'data'}, "
                            f"{tmp_path}; pass --annotations DIR if they are elsewhere")
    with pytest.raises(LayoutError) as e:
        find_layout(r, annotations_dir=tmp_path / "none")
    assert str(e.value) == f"{tmp_path / 'none'}: annotation folder does not exist"
    with pytest.raises(LayoutError) as e:
        find_layout(r, annotations_dir=r, images_dir=tmp_path / "noimg")
    assert str(e.value) == f"{tmp_path / 'noimg'}: image folder does not exist; pass --images DIR"


def test_find_layout_candidates_in_order(tmp_path):
    # annotations in ROOT/data (only one split's reasons file): images are ROOT/data too
    r = tmp_path / "r"
    (r / "data").mkdir(parents=True)
    (r / "data" / reasons_file("val")).write_text("[]")
    assert find_layout(r) == Layout(images_dir=r / "data", annotations_dir=r / "data")
    # annotations in ROOT and in ROOT/data: ROOT wins, images are ROOT/data
    (r / actions_file("test")).write_text("{}")
    assert find_layout(r) == Layout(images_dir=r / "data", annotations_dir=r)
    # ROOT is an image folder not called data, the JSONs one level up
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    (tmp_path / A).write_text("{}")
    assert find_layout(imgs) == Layout(images_dir=imgs, annotations_dir=tmp_path)
    # JSONs one level up beside a data/ folder: the images are that data/
    (tmp_path / "data").mkdir()
    assert find_layout(imgs) == Layout(images_dir=tmp_path / "data", annotations_dir=tmp_path)
    # --images overrides the search
    assert find_layout(imgs, images_dir=r) == Layout(images_dir=r, annotations_dir=tmp_path)


def test_find_layout_beside_and_annotations_override(tmp_path):
    (tmp_path / A).write_text("{}")
    assert find_layout(tmp_path) == Layout(images_dir=tmp_path, annotations_dir=tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    # --annotations given: ROOT's own data/ is the image folder when the annotations have none
    (tmp_path / "data").mkdir()
    assert find_layout(tmp_path, annotations_dir=other) == Layout(
        images_dir=tmp_path / "data", annotations_dir=other)
    (other / "data").mkdir()
    assert find_layout(tmp_path, annotations_dir=other) == Layout(
        images_dir=other / "data", annotations_dir=other)


def test_find_layout_unreadable(tmp_path, monkeypatch):
    (tmp_path / A).write_text("{}")
    modes = []
    monkeypatch.setattr(os, "access", lambda p, mode: modes.append((Path(p), mode)) or False)
    with pytest.raises(LayoutError) as e:
        find_layout(tmp_path)
    assert str(e.value) == f"{tmp_path}: image folder is not readable; check its permissions"
    assert modes == [(tmp_path, os.R_OK | os.X_OK)]
    monkeypatch.undo()

    def denied(self):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "is_file", denied)
    with pytest.raises(LayoutError) as e:
        find_layout(tmp_path)
    assert str(e.value) == f"{tmp_path / A}: permission denied; make it readable"


# ----------------------------------------------------------------------------- loading


def test_load_json_errors(tmp_path, monkeypatch):
    p = tmp_path / A
    cases = [
        (b'{"images": [],\n  x}', f"{p}: not valid JSON at line 2 column 3: Expecting property "
         "name enclosed in double quotes; restore the file from the released copy"),
        (b'{ \xff}', f"{p}: not UTF-8 text (byte 2); expected a JSON annotation file"),
        (b"[" * 200_000, f"{p}: JSON nested too deeply to be an annotation file"),
        (b'{"images": [], "annotations": [], "images": [], "b": 1, "b": 2, "b": 3}',
         f"{p}: at $ the key(s) ['b', 'images'] appear more than once (JSON readers keep only "
         "the last, so entries would vanish); merge them into one and re-run"),
    ]
    for raw, msg in cases:
        p.write_bytes(raw)
        with pytest.raises(AnnotationError) as e:
            oia_format._load_json(p)
        assert str(e.value) == msg
    p.write_bytes('\ufeff{"images": [], "annotations": []}'.encode())
    assert oia_format._load_json(p) == {"images": [], "annotations": []}

    def refuse(err):
        def read_bytes(self):
            raise err
        return read_bytes

    monkeypatch.setattr(Path, "read_bytes", refuse(PermissionError(errno.EACCES, "no")))
    with pytest.raises(AnnotationError) as e:
        oia_format._load_json(p)
    assert str(e.value) == f"{p}: permission denied; make the file readable"
    monkeypatch.setattr(Path, "read_bytes", refuse(OSError(errno.EIO, "Input/output error")))
    with pytest.raises(AnnotationError) as e:
        oia_format._load_json(p)
    assert str(e.value) == f"{p}: cannot read (Input/output error)"


def test_dup_keys_sorted_once_each():
    d = oia_format._pairs([("z", 1), ("a", 2), ("z", 3), ("a", 4), ("z", 5), ("m", 6)])
    assert d == {"z": 5, "a": 4, "m": 6}
    assert dup_keys(d) == ["a", "z"]
    plain = oia_format._pairs([("a", 1), ("b", 2)])
    assert type(plain) is dict and plain == {"a": 1, "b": 2}
    assert dup_keys(plain) == [] and dup_keys([1]) == [] and dup_keys(None) == []


def test_long_integers_become_markers_at_twenty_digits(tmp_path):
    big = "7" * 5000
    images = (f'[{{"id": {MAX_ID}, "file_name": "max.jpg"}}, '
              f'{{"id": {MAX_ID + 1}, "file_name": "over.jpg"}}, '
              f'{{"id": {10**19}, "file_name": "twenty.jpg"}}, '
              f'{{"id": -{big}, "file_name": "neg.jpg"}}, '
              f'{{"id": 1, "file_name": "one.jpg"}}]')
    anns = f'[{{"id": {MAX_ID}, "category": [1, 0, 0, 0]}}, {{"id": 1, "category": [{big}, 0, 0, 0]}}]'
    text = f'{{"images": {images}, "annotations": {anns}}}'
    reasons = [{"reason": R1, "file_name": n}
               for n in ("max.jpg", "over.jpg", "twenty.jpg", "neg.jpg", "one.jpg")]
    recs = read(tmp_path, None, None, reasons, actions_text=text)
    got = [(r.file_name, r.image_id, r.actions, r.details) for r in recs]
    bad = "(expected an integer from 0 to 2**63-1)"
    assert got == [
        ("max.jpg", MAX_ID, [1, 0, 0, 0],
         [f"{POSITIONAL_NOTE}: the annotation of image id {MAX_ID} is annotations[0]; the "
          f"official OIA loader reads annotations[{MAX_ID}] for it"]),
        ("over.jpg", None, None, [f"invalid_annotation: bad image id {MAX_ID + 1} {bad}"]),
        ("twenty.jpg", None, None,
         [f"invalid_annotation: bad image id <an integer of 20 digits> {bad}"]),
        ("neg.jpg", None, None,
         [f"invalid_annotation: bad image id <an integer of 5000 digits> {bad}"]),
        ("one.jpg", 1, None, ["invalid_annotation: annotations[1].category[0] is <an integer "
                              "of 5000 digits>; every entry must be 0 or 1"]),
    ]
    assert oia_format._type_name(oia_format._BigInt("-123")) == "an integer of 3 digits"


def test_type_names_and_bits():
    tn = oia_format._type_name
    assert [tn(None), tn({}), tn([]), tn("s"), tn(True), tn(1), tn(1.5)] == [
        "null", "an object", "a list", "a string", "a boolean", "a int", "a float"]
    bits = oia_format._bits
    assert bits([1.0, 0.0, 1, 0], (4, 5), "c") == ([1, 0, 1, 0], None)
    assert all(type(x) is int for x in bits([1.0, 0.0, 1, 0], (4,), "c")[0])
    assert bits([1, 0, 0, 0, 1], (4, 5), "c") == ([1, 0, 0, 0, 1], None)
    assert bits("x", (4, 5), "c") == (None, "c is a string, expected a list of 4 values 0/1")
    assert bits([0] * 3, (4, 5), "c") == (None, "c has 3 entries, expected 4 or 5")
    assert bits([0] * 6, (21,), "r") == (None, "r has 6 entries, expected 21")
    for v in (True, 2, -1, float("nan"), 0.5, "1", None):
        assert bits([0, 1, v, v], (4,), "c") == (None, f"c[2] is {v!r}; every entry must be 0 or 1")
    assert oia_format._is_bit(False) is False
    assert oia_format._is_bit(1) is True and oia_format._is_bit(0.0) is True


def test_bad_text_names_the_surrogate():
    assert oia_format._bad_text("ok.jpg") is None
    assert oia_format._bad_text("ab\ud800.jpg") == (
        "contains a lone surrogate '\\ud800' at character 2 (not Unicode text)")


# ----------------------------------------------------------------------------- path checks


def test_unsafe_path_reason_each_rule(tmp_path):
    empty = "file name is empty or has surrounding whitespace"
    absolute = "file name is an absolute path"
    assert [unsafe_path_reason(n, None) for n in ("", " a.jpg", "a.jpg\n", "a\0b")] == [
        empty, empty, empty, "file name contains a NUL character"]
    for n in ("/a.jpg", "\\a.jpg", "C:a.jpg", "z:\\a.jpg"):
        assert unsafe_path_reason(n, None) == absolute
    for n in ("..", "a/../b.jpg", "a\\..\\b.jpg"):
        assert unsafe_path_reason(n, None) == "file name contains '..'"
    assert unsafe_path_reason("1:a.jpg", None) is None
    assert unsafe_path_reason("a..b/c..jpg", None) is None
    img = tmp_path / "data"
    (img / "sub").mkdir(parents=True)
    (tmp_path / "data2").mkdir()
    (tmp_path / "data2" / "x.jpg").write_bytes(b"x")
    os.symlink(tmp_path / "data2", img / "out")
    os.symlink(tmp_path / "data2" / "x.jpg", img / "plain.jpg")
    os.symlink(img / "sub", img / "in")
    assert unsafe_path_reason("out/x.jpg", None) is None  # no folder: text rules only
    assert unsafe_path_reason("out/x.jpg", img) == (
        f"file name resolves outside the image folder (to {tmp_path / 'data2' / 'x.jpg'})")
    assert unsafe_path_reason("out\\x.jpg", img) == (
        f"file name resolves outside the image folder (to {tmp_path / 'data2' / 'x.jpg'})")
    assert unsafe_path_reason("plain.jpg", img) == (
        f"file name resolves outside the image folder (to {tmp_path / 'data2' / 'x.jpg'})")
    assert unsafe_path_reason("in/y.jpg", img) is None
    assert unsafe_path_reason("sub/y.jpg", img) is None
    assert unsafe_path_reason("missing.jpg", img) is None


# ----------------------------------------------------------------------------- reading


def test_top_level_shapes(tmp_path):
    ap = tmp_path / A
    cases = [
        ("[]", "at $ expected an object with 'images' and 'annotations' lists, found a list"),
        ('{"images": "x", "annotations": []}', "at $.images expected a list, found a string"),
        ('{"images": [], "annotations": 3}', "at $.annotations expected a list, found a int"),
    ]
    for text, what in cases:
        ap.write_text(text)
        with pytest.raises(AnnotationError) as e:
            read_split("train", ap, None)
        assert str(e.value) == (f"{ap}: {what}; this is not a BDD-OIA annotation file of the "
                                "released format")
    keys = {f"k{i}": 0 for i in range(10)}
    for missing, present in (("images", {"annotations": []}), ("annotations", {"images": []})):
        ap.write_text(json.dumps({**keys, **present}))
        with pytest.raises(AnnotationError) as e:
            read_split("train", ap, None)
        shown = sorted([*keys, *present])[:8]
        assert str(e.value) == (f"{ap}: at $ expected key '{missing}' (a list), found keys "
                                f"{shown}; this is not a BDD-OIA actions file")
    rp = tmp_path / R
    rp.write_text("{}")
    with pytest.raises(AnnotationError) as e:
        read_split("train", None, rp)
    assert str(e.value) == (f"{rp}: at $ expected a list of {{'reason', 'file_name'}} objects, "
                            "found an object; this is not a BDD-OIA annotation file of the "
                            "released format")


def test_image_entries_and_their_annotations(tmp_path):
    images = [
        {"id": 0, "file_name": "a.jpg"},             # 5 entries, confuse 1
        {"image_id": 1, "file_name": "b.jpg"},       # image_id key, 4 entries
        7,                                           # not an object
        {"id": 3},                                   # no file name
        {"id": 4, "file_name": ""},                  # empty name
        {"id": 5, "file_name": "../up.jpg"},         # unsafe
        {"id": 6, "file_name": "a.jpg"},             # same name as images[0]
        {"id": True, "file_name": "c.jpg"},          # bad id
        {"id": 10, "file_name": "e.jpg"},            # id used twice
        {"id": 10, "file_name": "f.jpg"},
        {"id": 11, "file_name": "g.jpg"},            # no annotation
        {"id": 13, "file_name": "i.jpg"},            # two annotations disagree
        {"id": 14, "file_name": "j.jpg"},            # two identical annotations
        {"id": 15, "file_name": "k.jpg"},            # a bad category entry
        {"id": 16, "file_name": "l.jpg"},            # all zero
        {"id": 2, "file_name": "m.jpg", "image_id": 99},  # "id" wins over "image_id"
    ]
    anns = [
        {"id": 0, "category": [1, 0, 0, 0, 1]},      # [0]
        {"image_id": 1, "category": [0, 1, 0, 0]},   # [1]
        {"id": 5, "category": [0, 0, 1, 0]},         # [2]
        {"id": 6, "category": [0, 0, 0, 1, 0]},      # [3]
        {"id": 13, "category": [1, 0, 0, 0]},        # [4]
        {"id": 13, "category": [0, 1, 0, 0]},        # [5]
        {"id": 14, "category": [0, 1, 1, 0]},        # [6]
        {"id": 14, "category": [0, 1, 1, 0]},        # [7]
        {"id": 15, "category": [1, 0, 2, 0]},        # [8]
        {"id": 16, "category": [0, 0, 0, 0]},        # [9]
        {"id": 10, "category": [1, 0, 0, 0]},        # [10]
        {"id": 2, "image_id": 99, "category": [1, 0, 0, 0]},   # [11] refers to 99: unmatched
        {"id": 2, "category": [0, 0, 0, 1]},         # [12]
        [],                                          # [13] not an object
        {"id": -1, "category": [1, 0, 0, 0]},        # [14] bad id
        {"id": 50, "category": [1, 0, 0, 0]},        # [15] no image has id 50
        {"id": 50, "category": [1, 0, 0, 0]},        # [16]
    ]
    names = ["a.jpg", "b.jpg", "../up.jpg", "c.jpg", "e.jpg", "f.jpg", "g.jpg", "i.jpg",
             "j.jpg", "k.jpg", "l.jpg", "m.jpg"]
    reasons = [{"reason": R0 if n == "l.jpg" else R1, "file_name": n} for n in names]
    recs = read(tmp_path, images, anns, reasons)
    ia = "invalid_annotation"
    pos = POSITIONAL_NOTE
    expected = [
        ("a.jpg", True, f"{A}:images[0]", 0, [1, 0, 0, 0], R1, 1, 5, ["confuse"],
         ["confuse: category[4] (confuse) is 1; the reference protocol drops it"]),
        ("b.jpg", True, f"{A}:images[1]", 1, [0, 1, 0, 0], R1, None, 4, [], []),
        (f"<{A}:images[2]>", False, f"{A}:images[2]", None, None, None, None, None, [ia],
         [f"{ia}: image entry is a int, not an object"]),
        # an unnamed image entry still claims its id (its annotation is no orphan)
        (f"<{A}:images[3]>", False, f"{A}:images[3]", 3, None, None, None, None, [ia],
         [f"{ia}: image entry has file_name None, not a name",
          f"{ia}: no annotation refers to image id 3"]),
        (f"<{A}:images[4]>", False, f"{A}:images[4]", 4, None, None, None, None, [ia],
         [f"{ia}: image entry has file_name '', not a name",
          f"{ia}: no annotation refers to image id 4"]),
        ("../up.jpg", True, f"{A}:images[5]", 5, [0, 0, 1, 0], R1, None, 4, [ia],
         [f"{ia}: unsafe path: file name contains '..'",
          f"{pos}: the annotation of image id 5 is annotations[2]; the official OIA loader "
          "reads annotations[5] for it"]),
        ("a.jpg", True, f"{A}:images[6]", 6, [0, 0, 0, 1], R1, 0, 5, ["duplicate_record"],
         [f"duplicate_record: same file_name as {A}:images[0]",
          f"{pos}: the annotation of image id 6 is annotations[3]; the official OIA loader "
          "reads annotations[6] for it"]),
        ("c.jpg", True, f"{A}:images[7]", None, None, R1, None, None, [ia],
         [f"{ia}: bad image id True (expected an integer from 0 to 2**63-1)"]),
        ("e.jpg", True, f"{A}:images[8]", 10, None, R1, None, None, [ia],
         [f"{ia}: image id 10 is used by 2 image entries; annotation is ambiguous"]),
        ("f.jpg", True, f"{A}:images[9]", 10, None, R1, None, None, [ia],
         [f"{ia}: image id 10 is used by 2 image entries; annotation is ambiguous"]),
        ("g.jpg", True, f"{A}:images[10]", 11, None, R1, None, None, [ia],
         [f"{ia}: no annotation refers to image id 11"]),
        ("i.jpg", True, f"{A}:images[11]", 13, None, R1, None, None, [ia],
         [f"{ia}: 2 annotations for image id 13 disagree (annotations[4, 5])"]),
        ("j.jpg", True, f"{A}:images[12]", 14, [0, 1, 1, 0], R1, None, 4, [],
         ["note: 2 identical annotations for image id 14",
          f"{pos}: the annotation of image id 14 is annotations[6]; the official OIA loader "
          "reads annotations[14] for it"]),
        ("k.jpg", True, f"{A}:images[13]", 15, None, R1, None, None, [ia],
         [f"{pos}: the annotation of image id 15 is annotations[8]; the official OIA loader "
          "reads annotations[15] for it",
          f"{ia}: annotations[8].category[2] is 2; every entry must be 0 or 1"]),
        ("l.jpg", True, f"{A}:images[14]", 16, [0, 0, 0, 0], R0, None, 4,
         ["empty_actions", "empty_reasons"],
         [f"{pos}: the annotation of image id 16 is annotations[9]; the official OIA loader "
          "reads annotations[16] for it",
          "empty_actions: all four actions are 0", "empty_reasons: all 21 explanations are 0"]),
        ("m.jpg", True, f"{A}:images[15]", 2, [0, 0, 0, 1], R1, None, 4, [],
         [f"{pos}: the annotation of image id 2 is annotations[12]; the official OIA loader "
          "reads annotations[2] for it"]),
        (f"<{A}:annotations[13]>", False, f"{A}:annotations[13]", None, None, None, None, None,
         [ia], [f"{ia}: annotation is a list, not an object"]),
        (f"<{A}:annotations[14]>", False, f"{A}:annotations[14]", None, None, None, None, None,
         [ia], [f"{ia}: annotation has bad image id -1"]),
        (f"<{A}:annotations[11]>", False, f"{A}:annotations[11]", 99, None, None, None, None,
         [ia], [f"{ia}: annotation refers to image id 99, which no image entry has"]),
        (f"<{A}:annotations[15]>", False, f"{A}:annotations[15]", 50, None, None, None, None,
         [ia], [f"{ia}: annotation refers to image id 50, which no image entry has"]),
        (f"<{A}:annotations[16]>", False, f"{A}:annotations[16]", 50, None, None, None, None,
         [ia], [f"{ia}: annotation refers to image id 50, which no image entry has"]),
    ]
    assert [state(r) for r in recs] == expected


def test_repeated_keys_in_entries(tmp_path):
    text = ('{"images": [{"id": 0, "file_name": "a.jpg"}, '
            '{"id": 1, "id": 5, "file_name": "b.jpg"}, '
            '{"id": 2, "file_name": "c.jpg"}, {"id": 3, "file_name": "d.jpg"}], '
            '"annotations": [{"id": 0, "category": [1, 0, 0, 0], "category": [0, 1, 0, 0]}, '
            '{"id": 5, "category": [1, 0, 0, 0]}, '
            '{"id": 6, "image_id": 2, "image_id": 2, "category": [1, 0, 0, 0]}, '
            '{"id": 3, "category": [1, 0, 0, 0], "x": 1, "x": 2}]}')
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]
    recs = read(tmp_path, None, None, [{"reason": R1, "file_name": n} for n in names],
                actions_text=text)
    ia = "invalid_annotation"
    assert [(r.file_name, r.image_id, r.actions, r.details) for r in recs] == [
        ("a.jpg", 0, None, [f"{ia}: annotations[0] has the key(s) ['category'] more than once; "
                            "which is meant is unknown"]),
        ("b.jpg", None, None, [f"{ia}: image entry has the key(s) ['id'] more than once; which "
                               "value is meant is unknown"]),
        ("c.jpg", 2, None, [f"{ia}: no annotation refers to image id 2"]),
        ("d.jpg", 3, None, [f"{ia}: annotations[3] has the key(s) ['x'] more than once; which "
                            "is meant is unknown"]),
        (f"<{A}:annotations[2]>", None, None,
         [f"{ia}: annotation has the key(s) ['image_id'] more than once; which image it belongs "
          "to is unknown"]),
    ]  # b.jpg's id 5 is taken as claimed: annotations[1] is no orphan


def test_repeated_id_key_of_an_invalid_id_claims_nothing(tmp_path):
    text = ('{"images": [{"id": 1, "id": -5, "file_name": "b.jpg"}], '
            '"annotations": [{"id": -5, "category": [1, 0, 0, 0]}, '
            '{"id": 1, "category": [1, 0, 0, 0]}]}')
    recs = read(tmp_path, None, None, [{"reason": R1, "file_name": "b.jpg"}], actions_text=text)
    assert [(r.file_name, r.image_id) for r in recs] == [
        ("b.jpg", None), (f"<{A}:annotations[0]>", None), (f"<{A}:annotations[1]>", 1)]


def test_surrogate_names(tmp_path):
    text = ('{"images": [{"id": 0, "file_name": "\\ud800a.jpg"}], "annotations": '
            '[{"id": 0, "category": [1, 0, 0, 0]}]}')
    rtext = ('[{"reason": ' + json.dumps(R1) + ', "file_name": "b\\udfff.jpg"}, '
             '{"reason": ' + json.dumps(R1) + ', "file_name": 4}]')
    recs = read(tmp_path, None, None, None, actions_text=text, reasons_text=rtext)
    assert [(r.file_name, r.named, r.actions, r.details) for r in recs] == [
        (f"<{A}:images[0]>", False, [1, 0, 0, 0],
         ["invalid_annotation: image entry has file_name '\\ud800a.jpg' contains a lone "
          "surrogate '\\ud800' at character 0 (not Unicode text)"]),
        (f"<{R}:[0]>", False, None,
         ["invalid_annotation: reason row has file_name 'b\\udfff.jpg' contains a lone "
          "surrogate '\\udfff' at character 1 (not Unicode text)"]),
        (f"<{R}:[1]>", False, None, ["invalid_annotation: reason row has file_name 4, not a name"]),
    ]


def test_reason_rows(tmp_path):
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg", "f.jpg"]
    images = [{"id": i, "file_name": n} for i, n in enumerate(names)]
    anns = [{"id": i, "category": [1, 0, 0, 0]} for i in range(len(names))]
    r2 = [0, 1] + [0] * 19
    rtext = json.dumps([
        {"reason": R1, "file_name": "b.jpg"},             # [0]
        None,                                             # [1]
        {"reason": R1, "file_name": "b.jpg"},             # [2] same again
        {"reason": R1, "file_name": "c.jpg"},             # [3]
        {"reason": r2, "file_name": "c.jpg"},             # [4] disagrees
        {"reason": [0] * 20, "file_name": "d.jpg"},       # [5] 20 entries
        {"reason": R1, "file_name": "zz.jpg"},            # [6] orphan
        {"reason": [2] * 21, "file_name": "../o.jpg"},    # [7] orphan, invalid, unsafe
        {"file_name": ""},                                # [8]
        {"reason": R1, "file_name": "e.jpg"},             # [9]
        {"reason": R1, "file_name": "f.jpg"},             # [10]
        {"reason": "x", "file_name": "f.jpg"},            # [11] disagrees, invalid
    ])[:-1] + ', {"reason": [], "reason": [], "file_name": "e.jpg"}]'  # [12] repeated key
    recs = read(tmp_path, images, anns, None, reasons_text=rtext)
    ia = "invalid_annotation"
    got = [(r.file_name, r.named, r.source, r.reasons, r.issues, r.details) for r in recs]
    assert got == [
        ("a.jpg", True, f"{A}:images[0]", None, ["missing_reasons"],
         [f"missing_reasons: {R} has no row for this file"]),
        ("b.jpg", True, f"{A}:images[1]", R1, [], []),
        ("c.jpg", True, f"{A}:images[2]", None, [ia],
         [f"{ia}: 2 reason rows for this file disagree ({R}:[3, 4])"]),
        ("d.jpg", True, f"{A}:images[3]", None, [ia],
         [f"{ia}: {R}:[5].reason has 20 entries, expected 21"]),
        ("e.jpg", True, f"{A}:images[4]", R1, [], []),
        ("f.jpg", True, f"{A}:images[5]", None, [ia],
         [f"{ia}: 2 reason rows for this file disagree ({R}:[10, 11])"]),
        (f"<{R}:[1]>", False, f"{R}:[1]", None, [ia], [f"{ia}: reason row is null, not an object"]),
        (f"<{R}:[8]>", False, f"{R}:[8]", None, [ia], [f"{ia}: reason row has file_name '', not a name"]),
        (f"<{R}:[12]>", False, f"{R}:[12]", None, [ia],
         [f"{ia}: reason row has the key(s) ['reason'] more than once"]),
        ("b.jpg", True, f"{R}:[2]", R1, ["duplicate_record"],
         ["duplicate_record: second reason row for b.jpg (first is [0])"]),
        ("c.jpg", True, f"{R}:[4]", r2, ["duplicate_record"],
         ["duplicate_record: second reason row for c.jpg (first is [3])"]),
        ("zz.jpg", True, f"{R}:[6]", R1, ["orphan_reasons"],
         [f"orphan_reasons: reason row {R}:[6] names an image that {A} lacks"]),
        ("../o.jpg", True, f"{R}:[7]", None, ["orphan_reasons", ia],
         [f"orphan_reasons: reason row {R}:[7] names an image that {A} lacks",
          f"{ia}: [7].reason[0] is 2; every entry must be 0 or 1",
          f"{ia}: unsafe path: file name contains '..'"]),
        ("f.jpg", True, f"{R}:[11]", None, ["duplicate_record"],
         ["duplicate_record: second reason row for f.jpg (first is [10])"]),
    ]
    assert all(not r.has_image_entry for r in recs if r.file_name == "zz.jpg")


def test_one_reason_row_serves_every_image_entry_of_its_name(tmp_path):
    images = [{"id": 0, "file_name": "a.jpg"}, {"id": 1, "file_name": "a.jpg"}]
    anns = [{"id": 0, "category": [1, 0, 0, 0]}, {"id": 1, "category": [0, 1, 0, 0]}]
    recs = read(tmp_path, images, anns, [{"reason": R1, "file_name": "a.jpg"}])
    assert [(r.reasons, r.issues) for r in recs] == [(R1, []), (R1, ["duplicate_record"])]
    recs[0].reasons[0] = 0
    assert recs[1].reasons == R1  # each record its own list


def test_absent_files(tmp_path):
    images = [{"id": 0, "file_name": "a.jpg"}, 3]
    anns = [{"id": 0, "category": [0, 0, 0, 0]}]
    ap, rp = write(tmp_path, images, anns, [{"reason": R0, "file_name": "a.jpg"}])
    recs = read_split("train", ap, None, tmp_path)
    assert [(r.file_name, r.issues, r.details) for r in recs] == [
        ("a.jpg", ["missing_reasons", "empty_actions"],
         [f"missing_reasons: {R} is absent", "empty_actions: all four actions are 0"]),
        (f"<{A}:images[1]>", ["invalid_annotation"],
         ["invalid_annotation: image entry is a int, not an object"]),
    ]
    recs = read_split("train", None, rp, tmp_path)
    assert [(r.file_name, r.reasons, r.issues) for r in recs] == [
        ("a.jpg", R0, ["orphan_reasons", "empty_reasons"])]
    assert read_split("train", None, None) == []


# ----------------------------------------------------------------------------- datasets


def _two_split_copy(d: Path) -> None:
    for split, iid in (("train", 0), ("val", 3)):
        write_raw_split(d, split, [{"id": iid, "file_name": f"{split}.jpg"}],
                        [{"id": iid, "category": [1, 0, 0, 0]}],
                        [{"reason": R1, "file_name": f"{split}.jpg"}])


def test_read_dataset_notices_warnings_and_splits(tmp_path):
    _two_split_copy(tmp_path)
    (tmp_path / reasons_file("val")).unlink()
    (tmp_path / reasons_file("test")).write_text(json.dumps([{"reason": R1, "file_name": "t.jpg"}]))
    ds = read_dataset(tmp_path)
    assert ds.splits == ("train", "val", "test")
    assert [(r.split, r.file_name, r.issues) for r in ds.records] == [
        ("train", "train.jpg", []), ("val", "val.jpg", ["missing_reasons"]),
        ("test", "t.jpg", ["orphan_reasons"])]
    assert ds.notices == [
        f"split val: {reasons_file('val')} is absent; every image lacks reasons",
        f"split test: {actions_file('test')} is absent; every reason row is an orphan"]
    assert ds.warnings == [
        "split val: 1 of 1 records' annotations are not at list position = image id (first: "
        "val.jpg, image id 3); this tool joins by id, but the official OIA loader "
        "(annotations[img['id']]) would mis-join them. `bddoia apply` or write_split rewrites "
        "the files with ids = positions"]
    ds = read_dataset(tmp_path, splits=["test", "train"])
    assert ds.splits == ("test", "train") and [r.split for r in ds.records] == ["test", "train"]
    assert ds.notices == [f"split test: {actions_file('test')} is absent; every reason row is "
                          "an orphan"]
    assert ds.layout == Layout(images_dir=tmp_path, annotations_dir=tmp_path)


def test_read_dataset_refusals(tmp_path):
    _two_split_copy(tmp_path)
    with pytest.raises(LayoutError) as e:
        read_dataset(tmp_path, splits=["train", "dev"])
    assert str(e.value) == "unknown split 'dev'; splits are train, val, test"
    with pytest.raises(LayoutError) as e:
        read_dataset(tmp_path, splits=["test"])
    assert str(e.value) == f"{tmp_path}: no split has annotation files"
    ds = read_dataset(tmp_path, splits=["test", "val"])
    assert ds.notices == [f"split test: no annotation files in {tmp_path}"]
    for name in (reasons_file("val"), actions_file("val")):
        write_marker(tmp_path, "apply", [name], complete=False)
        with pytest.raises(LayoutError) as e:
            read_dataset(tmp_path)
        assert str(e.value) == (
            f"{tmp_path / name}: written by a `bddoia apply` run that did not finish (killed, "
            "or the disk filled); re-run `bddoia apply` with --force to write the dataset again")
    write_marker(tmp_path, "apply", [actions_file("val")], complete=True)
    assert read_dataset(tmp_path).splits == ("train", "val")


def test_positional_warnings_count_and_first():
    recs = [Record("test", "a.jpg", image_id=0), Record("test", "b.jpg", image_id=7),
            Record("test", "c.jpg", image_id=9)]
    recs[1].details += ["note: other", f"{POSITIONAL_NOTE}: x"]
    recs[2].details += [f"{POSITIONAL_NOTE}: y"]
    assert positional_warnings("test", recs) == [
        "split test: 2 of 3 records' annotations are not at list position = image id (first: "
        "b.jpg, image id 7); this tool joins by id, but the official OIA loader "
        "(annotations[img['id']]) would mis-join them. `bddoia apply` or write_split rewrites "
        "the files with ids = positions"]
    recs[1].details = [f"x {POSITIONAL_NOTE}"]
    recs[2].details = []
    assert positional_warnings("test", recs) == []


# ----------------------------------------------------------------------------- writing


def _recs(n: int) -> list[Record]:
    return [Record("val", f"r{i}.jpg", actions=[i % 2, 1, 0, 0],
                   reasons=[(i >> k) & 1 for k in range(21)]) for i in range(n)]


def test_write_split_exact_bytes_and_shuffle(tmp_path):
    recs = _recs(6)
    ap, rp = write_split(tmp_path, "val", recs)
    assert (ap, rp) == (tmp_path / actions_file("val"), tmp_path / reasons_file("val"))
    images = [{"id": i, "file_name": f"r{i}.jpg"} for i in range(6)]
    anns = [{"id": i, "category": [i % 2, 1, 0, 0]} for i in range(6)]
    rows = [{"reason": r.reasons, "file_name": r.file_name} for r in recs]
    assert ap.read_bytes() == json.dumps({"images": images, "annotations": anns},
                                         separators=(",", ":")).encode()
    shuffled = list(rows)
    random.Random(0).shuffle(shuffled)
    assert shuffled != rows
    assert json.loads(rp.read_bytes()) == shuffled
    assert b" " not in rp.read_bytes()
    write_split(tmp_path, "val", recs, seed=None)
    assert json.loads(rp.read_text()) == rows
    write_split(tmp_path, "val", recs, seed=5)
    again = list(rows)
    random.Random(5).shuffle(again)
    assert json.loads(rp.read_text()) == again


def test_write_split_category_length(tmp_path):
    recs = [Record("val", "a.jpg", actions=[1, 0, 0, 0], reasons=R1, confuse=1),
            Record("val", "b.jpg", actions=[0, 1, 0, 0], reasons=R1, confuse=0),
            Record("val", "c.jpg", actions=[0, 0, 1, 0], reasons=R1, category_len=5),
            Record("val", "d.jpg", actions=[0, 0, 0, 1], reasons=R1, category_len=4),
            Record("val", "e.jpg", actions=[1, 1, 0, 0], reasons=R1)]

    def cats(**kw):
        ap, _ = write_split(tmp_path, "val", recs, **kw)
        return [a["category"] for a in json.loads(ap.read_text())["annotations"]]

    assert cats() == [[1, 0, 0, 0, 1], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1],
                      [1, 1, 0, 0]]
    assert cats(category_len=4) == [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
                                    [1, 1, 0, 0]]
    assert cats(category_len=5) == [[1, 0, 0, 0, 1], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0],
                                    [0, 0, 0, 1, 0], [1, 1, 0, 0, 0]]


def test_write_split_refuses_records_without_vectors(tmp_path):
    for rec in (Record("val", "a.jpg", reasons=R1), Record("val", "b.jpg", actions=[1, 0, 0, 0])):
        with pytest.raises(ValueError) as e:
            write_split(tmp_path, "val", [rec])
        assert str(e.value) == f"record {rec.file_name} has no actions or reasons to write"
    assert not (tmp_path / actions_file("val")).exists()
