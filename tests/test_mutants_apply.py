"""apply's planning and its corrections readers, held to exact results and messages.

``plan_changes`` is pure (records and corrections in, records per split and the change log
out); the readers turn a table or a Label Studio export into corrections. Each test asserts
the whole result, so a changed condition, constant or message is seen (docs/MUTATION.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from bddoia_tools import apply as AP
from bddoia_tools.apply import (
    CHANGE_COLUMNS,
    ApplyResult,
    Correction,
    CorrectionError,
    plan_changes,
    read_corrections,
    read_labelstudio_corrections,
    read_table_corrections,
)
from bddoia_tools.errors import ConfigError
from bddoia_tools.labels import DEFAULT_LABEL_MAP
from bddoia_tools.oia_format import Record

R1 = [1] + [0] * 20


def rec(split: str, name: str, actions=(1, 0, 0, 0), reasons=R1, **kw) -> Record:
    return Record(split, name, actions=None if actions is None else list(actions),
                  reasons=None if reasons is None else list(reasons), **kw)


def log_row(split, name, change, label=None, old=None, new=None, source=""):
    return {"split": split, "file_name": name, "change": change, "label": label, "old": old,
            "new": new, "source": source}


# ----------------------------------------------------------------------------- small parsers


def test_label_index_codes_names_and_message():
    lm = DEFAULT_LABEL_MAP
    assert AP._label_index(" A3 ", lm, "w") == 3
    assert AP._label_index("R0", lm, "w") == 4
    assert AP._label_index("R20", lm, "w") == 24
    assert AP._label_index("STOP", lm, "w") == 1
    assert AP._label_index(" Obstacle: Car ", lm, "w") == 9
    with pytest.raises(CorrectionError) as e:
        AP._label_index("a0", lm, "f: row 2")
    assert str(e.value) == ("f: row 2: unknown label 'a0'; use a code (A0..A3, R0..R20) or a "
                            "label name such as 'stop'")


def test_bit_accepts_the_four_spellings_and_booleans():
    got = [AP._bit(v, "w") for v in ("0", "1", " 0.0", "1.0 ", 0, 1, 1.0, "TRUE", "false", True)]
    assert got == [0, 1, 0, 1, 0, 1, 1, 1, 0, 1]
    assert all(type(x) is int for x in got)
    for v in ("2", "yes", "", "01", "-1", None):
        with pytest.raises(CorrectionError) as e:
            AP._bit(v, "f: row 1")
        assert str(e.value) == (f"f: row 1: value {v!r} is not 0 or 1; write 1 (label present) "
                                "or 0 (absent), or set action=drop to remove the record")


def test_text_and_identity():
    assert [AP._text(v) for v in (None, float("nan"), " a ", 3, 0.5)] == ["", "", "a", "3", "0.5"]
    assert AP._identity({"split": " val ", "file_name": " a.jpg "}, "w") == ("val", "a.jpg", None)
    assert AP._identity({"split": "val", "released_split": "test", "file_name": "a.jpg",
                         "sha256": " ABC "}, "w") == ("test", "a.jpg", "abc")
    assert AP._identity({"split": "val", "released_split": float("nan"), "file_name": "a",
                         "sha256": float("nan")}, "w") == ("val", "a", None)
    cases = [
        ({"split": "dev", "file_name": "a"}, "w: split 'dev' is not one of train, val, test"),
        ({"released_split": "dev", "split": "val", "file_name": "a"},
         "w: released_split 'dev' is not one of train, val, test"),
        ({"file_name": "a"}, "w: split '' is not one of train, val, test"),
    ]
    for row, msg in cases:
        with pytest.raises(CorrectionError) as e:
            AP._identity(row, "w")
        assert str(e.value) == msg
    for fn in (None, "  ", 3):
        with pytest.raises(CorrectionError) as e:
            AP._identity({"split": "val", "file_name": fn}, "w")
        assert str(e.value) == ("w: empty file_name; give the image's file name as in the "
                                "annotation JSON")


# ----------------------------------------------------------------------------- tables


def _csv(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_table_corrections_exact(tmp_path):
    p = _csv(tmp_path / "c.csv",
             "split,file_name,label,value,action,sha256\n"
             "train,a.jpg,A1,1,,\n"
             "val,'=b.jpg,'stop,0,SET,ABCD\n"
             "test,c.jpg,,,drop,\n"
             "test,d.jpg,,, Drop ,\n")
    assert read_table_corrections(p) == [
        Correction("train", "a.jpg", "set", 1, 1, f"{p}: row 1 (line 2)", None),
        Correction("val", "=b.jpg", "set", 1, 0, f"{p}: row 2 (line 3)", "abcd"),
        Correction("test", "c.jpg", "drop", None, None, f"{p}: row 3 (line 4)", None),
        Correction("test", "d.jpg", "drop", None, None, f"{p}: row 4 (line 5)", None),
    ]
    q = tmp_path / "c.PARQUET"
    pd.DataFrame({"released_split": ["val"], "file_name": ["a.jpg"], "label": ["R2"],
                  "value": ["true"]}).to_parquet(q)
    assert read_table_corrections(q) == [
        Correction("val", "a.jpg", "set", 6, 1, f"{q}: row 1", None)]
    # "NA" and "" are text in a CSV, not missing values
    p = _csv(tmp_path / "na.csv", "split,file_name,label,value\nval,NA,A0,1\n")
    assert read_table_corrections(p)[0].file_name == "NA"


def test_table_corrections_messages(tmp_path):
    def fails(text: str) -> str:
        p = _csv(tmp_path / "c.csv", text)
        with pytest.raises(CorrectionError) as e:
            read_table_corrections(p)
        return str(e.value).replace(str(p), "P")

    assert fails("split,file_name,value\nval,a,1\n") == (
        "P: corrections table lacks columns ['label']; expected split, file_name, label, value "
        "(and optionally action = set | drop)")
    assert fails("file_name,label\na,A0\n") == (
        "P: corrections table lacks columns ['split', 'value']; expected split, file_name, "
        "label, value (and optionally action = set | drop)")
    assert fails("split,action\nval,drop\n") == (
        "P: corrections table lacks columns ['file_name']; expected split, file_name, label, "
        "value (and optionally action = set | drop)")
    assert fails("split,file_name,label,value,action\nval,a, ,1,set\n") == (
        "P: row 1 (line 2): empty label; give a label code or name, or action=drop")
    assert fails("split,file_name,action\nval,a,set\n") == (
        "P: row 1 (line 2): empty label; give a label code or name, or action=drop")
    assert fails("split,file_name,label,action\nval,a,A0,set\n") == (
        "P: row 1 (line 2): value '' is not 0 or 1; write 1 (label present) or 0 (absent), or "
        "set action=drop to remove the record")
    assert fails("split,file_name,label,value,action\nval,a,A0,1,Fix\n") == (
        "P: row 1 (line 2): action 'fix' is not 'set' or 'drop'")
    # released_split alone is enough
    p = _csv(tmp_path / "r.csv", "released_split,file_name,action\nval,a,drop\n")
    assert read_table_corrections(p) == [
        Correction("val", "a", "drop", None, None, f"{p}: row 1 (line 2)", None)]
    bad = tmp_path / "x.parquet"
    bad.write_bytes(b"not parquet")
    with pytest.raises(CorrectionError) as e:
        read_table_corrections(bad)
    assert str(e.value).startswith(f"{bad}: cannot read the corrections table (")
    assert str(e.value).endswith("); expected a CSV or Parquet file with columns split, "
                                 "file_name, label, value")


def test_read_corrections_dispatch(tmp_path):
    with pytest.raises(CorrectionError) as e:
        read_corrections(tmp_path / "none.csv")
    assert str(e.value) == f"{tmp_path / 'none.csv'}: corrections file not found"
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(CorrectionError, match="corrections file not found"):
        read_corrections(tmp_path / "d.csv")
    ls = tmp_path / "e.JSON"
    ls.write_text("[]")
    assert read_corrections(ls) == []
    t = _csv(tmp_path / "t.txt", "split,file_name,action\nval,a,drop\n")
    assert read_corrections(str(t)) == [
        Correction("val", "a", "drop", None, None, f"{t}: row 1 (line 2)", None)]


# ----------------------------------------------------------------------------- Label Studio


def _task(data, *annotations):
    return {"data": data, "annotations": list(annotations)}


def _ann(*results, cancelled=False):
    return {"was_cancelled": cancelled, "result": list(results)}


def _choice(ctrl, *values, type_="choices"):
    return {"from_name": ctrl, "type": type_, "value": {"choices": list(values)}}


def _ls(tmp_path, doc) -> Path:
    p = tmp_path / "ls.json"
    p.write_text(json.dumps(doc), encoding="utf-8")
    return p


def test_labelstudio_corrections_exact(tmp_path):
    p = _ls(tmp_path, [
        _task({"split": "val", "file_name": "a.jpg", "sha256": "AB"},
              _ann(_choice("actions", "left")),
              _ann(_choice("actions", "stop"), _choice("explanations", "road is clear",
                                                      "front car turning right"),
                   {"from_name": "explanations", "type": "textarea", "value": {"text": ["x"]}}),
              _ann(_choice("actions", "forward"), cancelled=True)),
        _task({"released_split": "test", "split": "train", "file_name": "b.jpg"}),  # not reviewed
        _task({"split": "train", "file_name": "c.jpg"},
              _ann(_choice("review", "drop this image"), _choice("actions", "left"))),
        _task({"split": "train", "file_name": "d.jpg"}, _ann()),
        _task({"split": "train", "file_name": "e.jpg"}, _ann(_choice("review", "keep"))),
    ])
    out = read_labelstudio_corrections(p)
    where_a = f"{p}: task 0 (val/a.jpg)"
    a_vec = [0] * 25
    a_vec[1] = a_vec[6] = a_vec[24] = 1
    d_src, e_src = f"{p}: task 3 (train/d.jpg)", f"{p}: task 4 (train/e.jpg)"
    assert out == (
        [Correction("val", "a.jpg", "set", j, v, where_a, "ab") for j, v in enumerate(a_vec)]
        + [Correction("train", "c.jpg", "drop", None, None, f"{p}: task 2 (train/c.jpg)", None)]
        + [Correction("train", "d.jpg", "set", j, 0, d_src, None) for j in range(25)]
        + [Correction("train", "e.jpg", "set", j, 0, e_src, None) for j in range(25)])
    # released_split wins over split
    p = _ls(tmp_path, [_task({"released_split": "test", "split": "train", "file_name": "b.jpg"},
                             _ann())])
    assert {(c.split, c.source) for c in read_labelstudio_corrections(p)} == {
        ("test", f"{p}: task 0 (test/b.jpg)")}


def test_labelstudio_refusals(tmp_path):
    def fails(doc) -> str:
        p = _ls(tmp_path, doc)
        with pytest.raises(CorrectionError) as e:
            read_labelstudio_corrections(p)
        return str(e.value).replace(str(p), "P")

    ok = {"split": "val", "file_name": "a.jpg"}
    not_ls = "; this is not a Label Studio export of a `bddoia export` project"
    assert fails({"a": 1}) == "P: expected a list of tasks (Label Studio's JSON export), found dict"
    assert fails([{"file_name": "a", "split": "val"}]) == (
        "P: task 0: this is Label Studio's JSON-MIN export (data fields at the top level); "
        "export the project as JSON (Export -> JSON), which apply reads")
    for task in ([], {"data": {"file_name": "a"}}, {"data": {"split": "val"}}, {"data": "x"}):
        assert fails([_task(ok), task]) == (
            "P: task 1: no data.split / data.file_name; this task was not made by `bddoia "
            "export --to labelstudio`")
    assert fails([{"data": ok, "annotations": {}}]) == (
        f"P: task 0: annotations is dict, expected a list{not_ls}")
    assert fails([_task(ok, 3)]) == f"P: task 0: annotations[0] is int, expected an object{not_ls}"
    assert fails([_task(ok, {"result": "x"})]) == (
        f"P: task 0: result is str, expected a list{not_ls}")
    assert fails([_task(ok, _ann(True))]) == (
        f"P: task 0: result[0] is bool, expected an object{not_ls}")
    assert fails([_task(ok, _ann({"from_name": "actions", "type": "choices", "value": []}))]) == (
        f"P: task 0: result[0].value is list, expected an object{not_ls}")
    assert fails([_task(ok, _ann({"from_name": "actions", "type": "choices",
                                  "value": {"choices": "left"}}))]) == (
        f"P: task 0: result[0].value.choices is str, expected a list{not_ls}")
    assert fails([_task(ok, _ann(_choice("actions", 3)))]) == (
        f"P: task 0: result[0].value.choices item is int, expected text{not_ls}")
    assert fails([_task(ok, _ann(_choice("actions", "road is clear")))]) == (
        "P: task 0 (val/a.jpg): choice 'road is clear' of 'actions' is not a label name of "
        "this label map; export and apply with the same --label-map")
    assert fails([_task(ok, _ann(_choice("explanations", "right")))]) == (
        "P: task 0 (val/a.jpg): choice 'right' of 'explanations' is not a label name of this "
        "label map; export and apply with the same --label-map")
    assert fails([_task(ok, _ann(_choice("explanations", "nope")))]).startswith(
        "P: task 0 (val/a.jpg): choice 'nope' of 'explanations'")
    assert fails([_task(ok, _ann(_choice("zz", "x"), _choice(None, "y"))),
                  _task(ok, _ann(_choice("zz", "x"), _choice("aa", "y", type_="rating")))]) == (
        "P: results from controls that `bddoia export` did not make: 'None' (task 0), "
        "'aa' (task 1), 'zz' (task 0); its project has only 'actions', 'explanations', "
        "'review' — export from the project made by `bddoia export --to labelstudio`")


def test_labelstudio_null_fields_are_empty(tmp_path):
    ok = {"split": "val", "file_name": "a.jpg"}
    p = _ls(tmp_path, [{"data": ok, "annotations": None},
                       _task(ok, {"result": None}),
                       _task(ok, _ann({"from_name": "actions", "type": "choices", "value": None},
                                      {"from_name": "review", "type": "choices",
                                       "value": {"choices": None}}))])
    out = read_labelstudio_corrections(p)
    assert [(c.source.rsplit(": ", 1)[-1], c.value) for c in out] == (
        [("task 1 (val/a.jpg)", 0)] * 25 + [("task 2 (val/a.jpg)", 0)] * 25)


def test_labelstudio_size_and_depth_bounds(tmp_path, monkeypatch):
    assert AP._json_depth(1) == 0
    assert AP._json_depth([]) == 1
    assert AP._json_depth({"a": [1, {"b": []}], "c": 2}) == 4
    deep: list = []
    for _ in range(40):
        deep = [deep]
    assert AP._json_depth(deep) == AP.MAX_LS_DEPTH + 1
    p = tmp_path / "d.json"
    for levels, ok in ((AP.MAX_LS_DEPTH, True), (AP.MAX_LS_DEPTH + 1, False)):
        doc: list = []
        for _ in range(levels - 1):
            doc = [doc]
        p.write_text(json.dumps(doc))
        if ok:
            assert AP._load_labelstudio(p) == doc
        else:
            with pytest.raises(CorrectionError) as e:
                AP._load_labelstudio(p)
            assert str(e.value) == (f"{p}: nested deeper than a Label Studio export may be "
                                    f"({AP.MAX_LS_DEPTH} levels); this is not a Label Studio "
                                    "export")
    p.write_text("[" * 100_000)
    with pytest.raises(CorrectionError) as e:
        AP._load_labelstudio(p)
    assert str(e.value) == (f"{p}: nested deeper than a Label Studio export may be "
                            f"({AP.MAX_LS_DEPTH} levels); this is not a Label Studio export")
    p.write_bytes(b"\xef\xbb\xbf[]")
    assert AP._load_labelstudio(p) == []
    p.write_bytes(b"[1,")
    with pytest.raises(CorrectionError) as e:
        AP._load_labelstudio(p)
    assert str(e.value).startswith(f"{p}: not a readable JSON file (")
    assert str(e.value).endswith("); export the Label Studio project as JSON")
    p.write_bytes(b'["\xff"]')
    with pytest.raises(CorrectionError, match="not a readable JSON file"):
        AP._load_labelstudio(p)
    p.write_bytes(b"[1, 2]   ")
    monkeypatch.setattr(AP, "MAX_LS_BYTES", 9)
    assert AP._load_labelstudio(p) == [1, 2]
    monkeypatch.setattr(AP, "MAX_LS_BYTES", 8)
    with pytest.raises(CorrectionError) as e:
        AP._load_labelstudio(p)
    assert str(e.value) == (f"{p}: 9 bytes is larger than a Label Studio export may be here (8);"
                            " export only the reviewed tasks")


def test_labelstudio_file_growing_past_the_bound_is_refused(tmp_path, monkeypatch):
    p = tmp_path / "g.json"
    p.write_bytes(b"[1, 2, 3]")
    monkeypatch.setattr(AP, "MAX_LS_BYTES", 8)
    real_stat = Path.stat
    monkeypatch.setattr(Path, "stat", lambda self, **kw: real_stat(tmp_path / "small"))
    (tmp_path / "small").write_bytes(b"1")
    with pytest.raises(CorrectionError) as e:
        AP._load_labelstudio(p)
    assert str(e.value) == (f"{p}: larger than a Label Studio export may be here (8 bytes); "
                            "export only the reviewed tasks")


# ----------------------------------------------------------------------------- plan_changes


def _c(split, name, action, label, value, source, sha=None) -> Correction:
    return Correction(split, name, action, label, value, source, sha)


def test_plan_changes_sets_drops_and_logs_exactly():
    recs = [rec("train", "a.jpg", source="s:a"), rec("train", "b.jpg", source="s:b"),
            rec("val", "c.jpg", actions=(0, 1, 0, 0, ), confuse=1, category_len=5, image_id=7,
                source="s:c"),
            rec("train", "d.jpg", source="s:d")]
    fixes = [_c("train", "a.jpg", "set", 0, 0, "f:1"),       # A0 1 -> 0
             _c("train", "a.jpg", "set", 4, 1, "f:2"),       # R0 already 1: no log
             _c("train", "a.jpg", "set", 24, 1, "f:3"),      # R20 0 -> 1
             _c("val", "c.jpg", "set", 3, 1, "f:4"),         # A3 0 -> 1
             _c("train", "a.jpg", "set", 0, 0, "f:5"),       # the same again: no second log
             _c("train", "b.jpg", "drop", None, None, "f:6"),
             _c("train", "b.jpg", "drop", None, None, "f:7")]  # dropped once
    out, log = plan_changes(recs, fixes)
    assert log == [log_row("train", "a.jpg", "set", "A0", 1, 0, "f:1"),
                   log_row("train", "a.jpg", "set", "R20", 0, 1, "f:3"),
                   log_row("val", "c.jpg", "set", "A3", 0, 1, "f:4"),
                   log_row("train", "b.jpg", "drop", source="f:6")]
    assert all(type(e["old"]) is int and type(e["new"]) is int for e in log[:3])
    assert sorted(out) == ["train", "val"]
    assert [(r.file_name, r.actions, r.reasons) for r in out["train"]] == [
        ("a.jpg", [0, 0, 0, 0], [1] + [0] * 19 + [1]), ("d.jpg", [1, 0, 0, 0], R1)]
    (c,) = out["val"]
    assert (c.split, c.file_name, c.image_id, c.actions, c.reasons, c.confuse, c.category_len,
            c.source) == ("val", "c.jpg", 7, [0, 1, 0, 1], R1, 1, 5, "s:c")
    assert recs[0].actions == [1, 0, 0, 0] and recs[0].reasons == R1  # inputs untouched


def test_plan_changes_codes_come_from_the_label_map():
    from bddoia_tools.labels import Label, LabelMap

    labs = tuple(Label(i, f"X{i}", lab.name, lab.group)
                 for i, lab in enumerate(DEFAULT_LABEL_MAP.labels))
    lm = LabelMap(labs, flip_pairs=(), source="t")
    _, log = plan_changes([rec("val", "a.jpg")], [_c("val", "a.jpg", "set", 5, 1, "f")], lm)
    assert log == [log_row("val", "a.jpg", "set", "X5", 0, 1, "f")]


def test_plan_changes_not_written_records():
    ok = rec("train", "ok.jpg", source="s:0")
    no_act = rec("train", "na.jpg", actions=None, source="s:1")
    no_act.flag("invalid_annotation", "x")
    no_rs = rec("train", "nr.jpg", reasons=None, source="s:2")
    no_rs.flag("missing_reasons", "y")
    orphan = rec("train", "or.jpg", actions=None, source="s:3")
    orphan.flag("orphan_reasons", "z")
    unnamed = Record.unnamed("train", "s:4", actions=[1, 0, 0, 0], reasons=R1)
    dup = rec("train", "ok.jpg", source="s:5")
    dup_flagged = rec("train", "ok.jpg", source="s:6")
    dup_flagged.flag("duplicate_record", "second")
    bare = rec("val", "bare.jpg", reasons=None, source="s:7")  # no issue recorded
    unsafe_name = rec("train", "../x.jpg", source="s:8")
    unsafe_src = rec("val", "link.jpg", source="s:9")
    win = rec("test", "C:\\w.jpg", source="s:10")
    nul = rec("test", "a\0.jpg", source="s:11")
    recs = [ok, no_act, no_rs, orphan, unnamed, dup, dup_flagged, bare, unsafe_name,
            unsafe_src, win, nul]
    out, log = plan_changes(recs, [], unsafe={("val", "link.jpg"): "resolves outside X",
                                              ("val", "nothere.jpg"): "ignored"})
    nw = "not writable in the released format"
    assert log == [
        log_row("train", "na.jpg", "not_written", source=f"s:1 (invalid_annotation: {nw})"),
        log_row("train", "nr.jpg", "not_written", source=f"s:2 (missing_reasons: {nw})"),
        log_row("train", "or.jpg", "not_written", source=f"s:3 (orphan_reasons: {nw})"),
        log_row("train", "<s:4>", "not_written", source=f"s:4 (duplicate record: {nw})"),
        log_row("train", "ok.jpg", "not_written", source=f"s:5 (duplicate record: {nw})"),
        log_row("train", "ok.jpg", "not_written", source=f"s:6 (duplicate_record: {nw})"),
        log_row("val", "bare.jpg", "not_written", source=f"s:7 (duplicate record: {nw})"),
        log_row("train", "../x.jpg", "not_written",
                source="s:8 (unsafe path: image name has a '..' component: never written)"),
        log_row("val", "link.jpg", "not_written",
                source="s:9 (unsafe path: resolves outside X: never written)"),
        log_row("test", "C:\\w.jpg", "not_written",
                source="s:10 (unsafe path: image name is an absolute path: never written)"),
        log_row("test", "a\0.jpg", "not_written",
                source="s:11 (unsafe path: image name holds a NUL character: never written)"),
    ]
    assert {s: [r.source for r in rs] for s, rs in out.items()} == {"train": ["s:0"]}
    # a correction naming a not-written record says why it was not written
    for fix, why in ((_c("train", "na.jpg", "set", 0, 1, "f:1"),
                      f"invalid_annotation: {nw}"),
                     (_c("val", "link.jpg", "drop", None, None, "f:1"),
                      "unsafe path: resolves outside X: never written"),
                     (_c("train", "zz.jpg", "drop", None, None, "f:1"),
                      "no such record in the released JSONs")):
        with pytest.raises(CorrectionError) as e:
            plan_changes(recs, [fix], unsafe={("val", "link.jpg"): "resolves outside X"})
        assert str(e.value) == (
            f"1 correction(s) match no writable record — f:1: {fix.split}/{fix.file_name}: "
            f"{why}; fix split/file_name (names are case-sensitive, as in the annotation JSON),"
            " or drop those rows")


def test_plan_changes_first_reason_of_a_not_written_key_is_kept():
    a = rec("train", "a.jpg", actions=None, source="s:0")
    a.flag("invalid_annotation", "x")
    b = rec("train", "a.jpg", reasons=None, source="s:1")
    b.flag("missing_reasons", "y")
    with pytest.raises(CorrectionError, match=r"f: train/a\.jpg: invalid_annotation: not "):
        plan_changes([a, b], [_c("train", "a.jpg", "drop", None, None, "f")])


def test_plan_changes_unmatched_listed_once_each_and_cut_at_ten():
    recs = [rec("val", "a.jpg")]
    fixes = [_c("val", f"n{i}.jpg", "set", j, 1, f"f:{i}") for i in range(12) for j in (0, 1)]
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, fixes)
    shown = "; ".join(f"f:{i}: val/n{i}.jpg: no such record in the released JSONs"
                      for i in range(10))
    assert str(e.value) == (f"12 correction(s) match no writable record — {shown}; … and 2 "
                            "more; fix split/file_name (names are case-sensitive, as in the "
                            "annotation JSON), or drop those rows")
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, fixes[:20])
    assert "10 correction(s)" in str(e.value) and "more" not in str(e.value)
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, fixes[:22])
    assert "11 correction(s)" in str(e.value) and "; … and 1 more;" in str(e.value)


def test_plan_changes_sha256():
    recs = [rec("val", "a.jpg"), rec("val", "b.jpg")]
    shas = {("val", "a.jpg"): "aa"}
    ok = [_c("val", "a.jpg", "set", 1, 1, "f:1", "aa"),
          _c("val", "b.jpg", "set", 1, 1, "f:2", "zz"),  # no sha256 known for b: not checked
          _c("val", "a.jpg", "set", 2, 1, "f:3")]
    _, log = plan_changes(recs, ok, image_sha256=shas)
    assert [e["label"] for e in log] == ["A1", "A1", "A2"]
    assert plan_changes(recs, [_c("val", "a.jpg", "set", 1, 1, "f", "bb")])[1][0]["label"] == "A1"
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, [_c("val", "a.jpg", "set", 1, 1, "f:9", "bb")], image_sha256=shas)
    assert str(e.value) == (
        "1 correction(s) match no writable record — f:9: val/a.jpg: the image's sha256 is not "
        "the exported one (the image changed since the export); fix split/file_name (names are "
        "case-sensitive, as in the annotation JSON), or drop those rows")


def test_plan_changes_conflicts():
    recs = [rec("val", "a.jpg"), rec("val", "b.jpg")]
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, [_c("val", "a.jpg", "set", 1, 1, "f:1"),
                            _c("val", "b.jpg", "set", 1, 0, "f:2"),
                            _c("val", "a.jpg", "set", 1, 0, "f:3")])
    assert str(e.value) == "f:3: disagrees with f:1 for val/a.jpg; keep one of the two rows"
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, [_c("val", "a.jpg", "drop", None, None, "f:1"),
                            _c("val", "a.jpg", "set", 1, 1, "f:2")])
    assert str(e.value) == ("f:2: changes a label of val/a.jpg, which another row drops; keep "
                            "either the drop or the change")
    with pytest.raises(CorrectionError) as e:
        plan_changes(recs, [_c("val", "a.jpg", "set", 1, 1, "f:1"),
                            _c("val", "a.jpg", "drop", None, None, "f:2")])
    assert str(e.value) == ("f:1: changes a label of val/a.jpg, which another row drops; keep "
                            "either the drop or the change")
    for label, value in ((None, 1), (1, None)):
        with pytest.raises(CorrectionError) as e:
            plan_changes(recs, [_c("val", "b.jpg", "set", label, value, "f:4")])
        assert str(e.value) == "f:4: a set without a label or value"
    # the same label on two records, and two drops of one record, do not conflict
    recs.append(rec("val", "c.jpg"))
    out, log = plan_changes(recs, [_c("val", "a.jpg", "set", 1, 1, "f:1"),
                                   _c("val", "b.jpg", "set", 1, 0, "f:2"),
                                   _c("val", "c.jpg", "drop", None, None, "f:3"),
                                   _c("val", "c.jpg", "drop", None, None, "f:4")])
    assert [(r.file_name, r.actions) for r in out["val"]] == [
        ("a.jpg", [1, 1, 0, 0]), ("b.jpg", [1, 0, 0, 0])]
    assert [(e["file_name"], e["change"], e["source"]) for e in log] == [
        ("a.jpg", "set", "f:1"), ("c.jpg", "drop", "f:3")]


def test_apply_result_count():
    res = ApplyResult(out=Path("o"), written={}, changes=[
        {"change": "set"}, {"change": "drop"}, {"change": "set"}])
    assert (res.count("set"), res.count("drop"), res.count("not_written")) == (2, 1, 0)
    assert (res.linked, res.seconds) == ({}, 0.0)
    assert CHANGE_COLUMNS == ("split", "file_name", "change", "label", "old", "new", "source")


# ----------------------------------------------------------------------------- I/O edge


def test_image_entry():
    assert AP._image_entry("a.jpg") == "data/a.jpg"
    assert AP._image_entry("s\\b.jpg") == "data/s/b.jpg"


def test_refuse_source_folders(tmp_path):
    root = tmp_path / "root"
    img, ann = root / "data", root
    img.mkdir(parents=True)
    msg = ("{out}: --out would write into the source dataset's annotation or image folder "
           "(its data/ resolves to {data}); choose a new folder (the source is never modified)")
    for out in (root, img, img / "sub", img / "data"):
        with pytest.raises(ConfigError) as e:
            AP._refuse_source_folders(out, img, ann)
        assert str(e.value) == msg.format(out=out, data=out / "data")
    # an out whose data/ holds the image folder, or is a symlink into it
    other_img = tmp_path / "imgs"
    other_img.mkdir()
    with pytest.raises(ConfigError):
        AP._refuse_source_folders(tmp_path / "o3", tmp_path / "o3" / "data" / "i", ann)
    out = tmp_path / "out"
    out.mkdir()
    (out / "data").symlink_to(img / "x", target_is_directory=True)
    with pytest.raises(ConfigError) as e:
        AP._refuse_source_folders(out, img, ann)
    assert str(e.value) == msg.format(out=out, data=img / "x")
    # siblings are fine
    for ok in (tmp_path / "new", root.parent / "root2", tmp_path / "imgsx"):
        AP._refuse_source_folders(ok, img, ann)
    AP._refuse_source_folders(tmp_path / "o2", other_img, tmp_path / "ann")


# ----------------------------------------------------------------------------- apply_corrections


def _copy(root: Path, outside: Path) -> Path:
    """A two-split copy: train a.png, sub/c.png, gone.png (no image), esc.png (a symlink out of
    data/); val b.png."""
    from bddoia_tools.oia_format import write_raw_split

    (root / "data" / "sub").mkdir(parents=True)
    for name in ("a.png", "b.png", "sub/c.png"):
        (root / "data" / name).write_bytes(name.encode())
    outside.write_bytes(b"secret")
    (root / "data" / "esc.png").symlink_to(outside)
    names = ["a.png", "sub/c.png", "gone.png", "esc.png"]
    write_raw_split(root, "train", [{"id": i, "file_name": n} for i, n in enumerate(names)],
                    [{"id": i, "category": [1, 0, 0, 0]} for i in range(4)],
                    [{"reason": R1, "file_name": n} for n in names])
    write_raw_split(root, "val", [{"id": 0, "file_name": "b.png"}],
                    [{"id": 0, "category": [0, 1, 0, 0, 0]}], [{"reason": R1, "file_name": "b.png"}])
    return root


def test_apply_corrections_exact(tmp_path):
    import hashlib

    import pyarrow.parquet as pq

    from bddoia_tools.outputs import marker_path
    from bddoia_tools.tables import read_parquet_meta

    root = _copy(tmp_path / "root", tmp_path / "secret.png")
    sha_c = hashlib.sha256(b"sub/c.png").hexdigest()
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value,action,sha256\n"
               "train,a.png,A1,1,,\n"
               f"train,sub/c.png,R1,1,,{sha_c.upper()}\n"
               "val,b.png,,,drop,\n")
    out = tmp_path / "new"
    res = AP.apply_corrections(root, str(fix), out)
    assert res.out == out
    assert res.written == {"train": 3, "val": 0}
    assert res.linked == {"hardlink": 2, "missing": 1}
    nw = (f"train_25k_images_actions.json:images[3] (unsafe path: resolves outside "
          f"{root / 'data'} (to {tmp_path / 'secret.png'}): never written)")
    assert res.changes == [
        log_row("train", "esc.png", "not_written", source=nw),
        log_row("train", "a.png", "set", "A1", 0, 1, "fix.csv: row 1 (line 2)"),
        log_row("train", "sub/c.png", "set", "R1", 0, 1, "fix.csv: row 2 (line 3)"),
        log_row("val", "b.png", "drop", source="fix.csv: row 3 (line 4)")]
    assert res.seconds > 0
    assert (out / "changes.csv").read_text() == (
        "split,file_name,change,label,old,new,source\n"
        f"train,esc.png,not_written,,,,{nw}\n"
        "train,a.png,set,A1,0,1,fix.csv: row 1 (line 2)\n"
        "train,sub/c.png,set,R1,0,1,fix.csv: row 2 (line 3)\n"
        "val,b.png,drop,,,,fix.csv: row 3 (line 4)\n")
    df = pd.read_parquet(out / "changes.parquet")
    assert list(df.columns) == list(CHANGE_COLUMNS)
    schema = pq.read_schema(out / "changes.parquet")
    assert [str(schema.field(c).type) for c in ("old", "new")] == ["int8", "int8"]
    assert df["old"].tolist()[1:3] == [0, 0] and pd.isna(df["old"][0])
    assert read_parquet_meta(out / "changes.parquet") == {
        "command": "apply", "root": str(root.resolve()), "corrections": str(fix.resolve())}
    train = json.loads((out / "train_25k_images_actions.json").read_text())
    assert train == {"images": [{"id": 0, "file_name": "a.png"}, {"id": 1, "file_name": "sub/c.png"},
                                {"id": 2, "file_name": "gone.png"}],
                     "annotations": [{"id": 0, "category": [1, 1, 0, 0]},
                                     {"id": 1, "category": [1, 0, 0, 0]},
                                     {"id": 2, "category": [1, 0, 0, 0]}]}
    assert json.loads((out / "val_25k_images_actions.json").read_text()) == {
        "images": [], "annotations": []}
    reasons = {r["file_name"]: r["reason"] for r in
               json.loads((out / "train_25k_images_reasons.json").read_text())}
    assert reasons["sub/c.png"] == [1, 1] + [0] * 19 and reasons["a.png"] == R1
    tables = ["changes.csv", "changes.parquet", "train_25k_images_actions.json",
              "train_25k_images_reasons.json", "val_25k_images_actions.json",
              "val_25k_images_reasons.json"]
    m = json.loads(marker_path(out, "apply").read_text())
    assert (m["complete"], sorted(m["files"])) == (True, sorted([*tables, "data/a.png",
                                                                 "data/sub/c.png"]))
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == sorted(
        [*tables, ".bddoia-apply.json", "data/a.png", "data/sub/c.png"])
    # again with --force and a drop of sub/c.png: its image and empty folder go, nothing else
    (out / "data" / "note.txt").write_text("user")
    fix2 = _csv(tmp_path / "fix2.csv", "split,file_name,action\ntrain,sub/c.png,drop\n")
    res = AP.apply_corrections(root, fix2, out, link="copy", force=True)
    assert res.linked == {"copy": 2, "missing": 1}  # a.png and b.png (no longer dropped)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == sorted(
        [*tables, ".bddoia-apply.json", "data", "data/a.png", "data/b.png", "data/note.txt"])
    assert res.changes[-1] == log_row("train", "sub/c.png", "drop", source="fix2.csv: row 1 (line 2)")
    assert (root / "data" / "sub" / "c.png").read_bytes() == b"sub/c.png"


def test_apply_corrections_checks_the_image_sha256(tmp_path):
    root = _copy(tmp_path / "root", tmp_path / "secret.png")
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value,sha256\n"
               "train,a.png,A1,1,00ff\n")
    with pytest.raises(CorrectionError) as e:
        AP.apply_corrections(root, fix, tmp_path / "new")
    assert "train/a.png: the image's sha256 is not the exported one" in str(e.value)
    # no image to hash (gone.png) or an unsafe one (esc.png, never read): not checked / refused
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value,sha256\n"
               "train,gone.png,A1,1,00ff\n")
    assert AP.apply_corrections(root, fix, tmp_path / "new").count("set") == 1
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value,sha256\n"
               "train,esc.png,A1,1,00ff\n")
    with pytest.raises(CorrectionError, match=r"esc\.png: unsafe path: resolves outside"):
        AP.apply_corrections(root, fix, tmp_path / "new2")


def test_apply_corrections_refusals(tmp_path):
    root = _copy(tmp_path / "root", tmp_path / "secret.png")
    fix = _csv(tmp_path / "fix.csv", "split,file_name,action\ntrain,a.png,drop\n")
    with pytest.raises(ConfigError) as e:
        AP.apply_corrections(root, fix, tmp_path / "new", link="symlink")
    assert str(e.value) == "unknown --link 'symlink'; choose hardlink, copy"
    with pytest.raises(ConfigError, match="would write into the source dataset"):
        AP.apply_corrections(root, fix, root / "data" / "x")
    assert not (tmp_path / "new").exists()


def test_labelstudio_controls_ranges_and_shapes(tmp_path):
    odd = tmp_path / "a: b"
    odd.mkdir()
    ok = {"split": "val", "file_name": "a.jpg"}
    p = odd / "ls.json"

    def fails(doc) -> str:
        p.write_text(json.dumps(doc), encoding="utf-8")
        with pytest.raises(CorrectionError) as e:
            read_labelstudio_corrections(p)
        return str(e.value).replace(str(p), "P")

    assert fails([_task(ok, _ann(_choice(7, "x")))]) == (
        "P: results from controls that `bddoia export` did not make: '7' (task 0); its project "
        "has only 'actions', 'explanations', 'review' — export from the project made by "
        "`bddoia export --to labelstudio`")
    assert fails([_task({"split": "dev", "file_name": "a.jpg"})]) == (
        "P: task 0: split 'dev' is not one of train, val, test")
    assert fails([["file_name"]]) == (
        "P: task 0: no data.split / data.file_name; this task was not made by `bddoia export "
        "--to labelstudio`")
    # the first action and the first explanation are in range; the first explanation is not
    # an action, the last action not an explanation
    assert fails([_task(ok, _ann(_choice("actions", "traffic light is green")))]).startswith(
        "P: task 0 (val/a.jpg): choice 'traffic light is green' of 'actions' is not a label")
    assert fails([_task(ok, _ann(_choice("explanations", "right")))]).startswith(
        "P: task 0 (val/a.jpg): choice 'right' of 'explanations' is not a label")
    p.write_text(json.dumps([
        {**_task({**ok, "sha256": "CD"}, _ann(
            {"from_name": "explanations", "type": "textarea", "value": {"text": ["x"]}},
            _choice("actions", "forward"), _choice("explanations", "traffic light is green"))),
         "file_name": "top-level too"},
        _task({**ok, "file_name": "d.jpg", "sha256": "EF"}, _ann(_choice("review", "drop this image")))]))
    out = read_labelstudio_corrections(p)
    assert [(c.file_name, c.label, c.value, c.sha256) for c in out if c.value or c.action == "drop"
            ] == [("a.jpg", 0, 1, "cd"), ("a.jpg", 4, 1, "cd"), ("d.jpg", None, None, "ef")]
    assert len(out) == 26


def test_labelstudio_reads_a_bounded_number_of_bytes(tmp_path, monkeypatch):
    p = _ls(tmp_path, [])
    asked = []
    real_open = Path.open

    def spy_open(self, *a, **kw):
        f = real_open(self, *a, **kw)
        real_read = f.read

        class Spy:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                f.close()

            def read(self, *n):
                asked.append(n)
                return real_read(*n)

        return Spy()

    monkeypatch.setattr(Path, "open", spy_open)
    assert AP._load_labelstudio(p) == []
    assert asked == [(AP.MAX_LS_BYTES + 1,)]


def _copy2(root: Path, outside: Path) -> Path:
    """train: a.png, sub\\c.png (a Windows-style name), gone1/gone2.png (no image), out\\x.png
    (data/out a symlink leading out); val: b.png; test: one invalid record only."""
    from bddoia_tools.oia_format import write_raw_split

    (root / "data" / "sub").mkdir(parents=True)
    for name in ("a.png", "b.png", "sub/c.png"):
        (root / "data" / name).write_bytes(name.encode())
    outside.mkdir()
    (outside / "x.png").write_bytes(b"secret")
    (root / "data" / "out").symlink_to(outside, target_is_directory=True)
    names = ["a.png", "sub\\c.png", "gone1.png", "gone2.png", "out\\x.png"]
    write_raw_split(root, "train", [{"id": i, "file_name": n} for i, n in enumerate(names)],
                    [{"id": i, "category": [1, 0, 0, 0]} for i in range(len(names))],
                    [{"reason": R1, "file_name": n} for n in names])
    write_raw_split(root, "val", [{"id": 0, "file_name": "b.png"}],
                    [{"id": 0, "category": [0, 1, 0, 0]}], [{"reason": R1, "file_name": "b.png"}])
    write_raw_split(root, "test", [{"id": 0, "file_name": "t.png"}],
                    [{"id": 0, "category": [0, 1, 0]}], [{"reason": R1, "file_name": "t.png"}])
    return root


def test_apply_corrections_windows_names_missing_images_and_empty_splits(tmp_path, monkeypatch):
    import hashlib
    import random

    root = _copy2(tmp_path / "root", tmp_path / "outside")
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value\ntrain,a.png,A0,1\n")
    out = tmp_path / "new"
    locks = []
    real_write_split = AP.write_split

    def spy(*a, **kw):
        locks.append(json.loads((Path(a[0]) / ".bddoia.lock").read_text())["command"])
        return real_write_split(*a, **kw)

    monkeypatch.setattr(AP, "write_split", spy)
    res = AP.apply_corrections(root, fix, out)
    assert locks == ["apply", "apply", "apply"]
    assert res.written == {"train": 4, "val": 1, "test": 0}
    assert res.linked == {"hardlink": 3, "missing": 2}
    assert 0 < res.seconds < 600
    assert (out / "data" / "sub" / "c.png").read_bytes() == b"sub/c.png"
    assert [(e["file_name"], e["change"]) for e in res.changes] == [
        ("out\\x.png", "not_written"), ("t.png", "not_written")]
    assert res.changes[0]["source"] == (
        f"train_25k_images_actions.json:images[4] (unsafe path: resolves outside {root / 'data'}"
        f" (to {tmp_path / 'outside' / 'x.png'}): never written)")
    # no change: the change log is its header alone
    assert (out / "changes.csv").read_text() == ("split,file_name,change,label,old,new,source\n"
                                                 "train,out\\x.png,not_written,,,,"
                                                 f"{res.changes[0]['source']}\n"
                                                 f"test,t.png,not_written,,,,{res.changes[1]['source']}\n")
    assert json.loads((out / "test_25k_images_actions.json").read_text()) == {
        "images": [], "annotations": []}
    # the reason rows in the order write_split's seed 0 gives
    rows = [{"reason": R1, "file_name": n} for n in ("a.png", "sub\\c.png", "gone1.png",
                                                      "gone2.png")]
    random.Random(0).shuffle(rows)
    assert json.loads((out / "train_25k_images_reasons.json").read_text()) == rows
    # a correction for the Windows-style name is checked against its image's sha256
    bad = _csv(tmp_path / "bad.csv", "split,file_name,label,value,sha256\n"
               "train,sub\\c.png,A1,1,00\n")
    with pytest.raises(CorrectionError, match="the image's sha256 is not the exported one"):
        AP.apply_corrections(root, bad, tmp_path / "new2")
    good = _csv(tmp_path / "good.csv", "split,file_name,label,value,sha256\n"
                f"train,sub\\c.png,A1,1,{hashlib.sha256(b'sub/c.png').hexdigest()}\n")
    assert AP.apply_corrections(root, good, tmp_path / "new3").count("set") == 1


def test_apply_corrections_empty_change_log(tmp_path):
    root = tmp_path / "root"
    (root / "data").mkdir(parents=True)
    (root / "data" / "a.png").write_bytes(b"a")
    from bddoia_tools.oia_format import write_raw_split

    write_raw_split(root, "val", [{"id": 0, "file_name": "a.png"}],
                    [{"id": 0, "category": [0, 1, 0, 0]}], [{"reason": R1, "file_name": "a.png"}])
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value\nval,a.png,A1,1\n")
    res = AP.apply_corrections(root, fix, tmp_path / "new")
    assert res.changes == [] and res.written == {"val": 1}
    assert (tmp_path / "new" / "changes.csv").read_text() == (
        "split,file_name,change,label,old,new,source\n")
    assert list(pd.read_parquet(tmp_path / "new" / "changes.parquet").columns) == list(CHANGE_COLUMNS)


def test_apply_corrections_force_and_out_checks(tmp_path):
    from bddoia_tools.errors import OutputExistsError
    from bddoia_tools.safe_paths import UnsafePathError

    root = _copy(tmp_path / "root", tmp_path / "secret.png")
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value\ntrain,a.png,A1,1\n")
    out = tmp_path / "new"
    AP.apply_corrections(root, fix, out)
    with pytest.raises(OutputExistsError, match="pass --force"):
        AP.apply_corrections(root, fix, out)  # force defaults to False
    user = tmp_path / "u"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    AP.apply_corrections(root, fix, user, force=True)  # writes beside a user's file
    assert (user / "notes.txt").read_text() == "mine"
    inside = tmp_path / "holds"
    inside.mkdir()
    fix_in = _csv(inside / "fix.csv", "split,file_name,label,value\ntrain,a.png,A1,1\n")
    with pytest.raises(OutputExistsError) as e:
        AP.apply_corrections(root, fix_in, inside, force=True)
    assert str(e.value) == (f"{inside} contains an input of `bddoia apply` ({fix_in}); writing "
                            "there could overwrite or delete it — choose another --out")
    sym = tmp_path / "sym"
    sym.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (sym / "data").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(UnsafePathError) as e:
        AP.apply_corrections(root, fix, sym, force=True)
    assert str(e.value) == (f"`bddoia apply` output {sym}: entry 'data/a.png' resolves outside "
                            f"{sym} (to {tmp_path / 'elsewhere' / 'a.png'}); it is never followed"
                            " — replace that symlinked folder by a real one")
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_apply_corrections_uses_the_label_map(tmp_path):
    from bddoia_tools.labels import Label, LabelMap

    root = _copy(tmp_path / "root", tmp_path / "secret.png")
    lm = LabelMap(tuple(Label(i, f"X{i}", lab.name, lab.group)
                        for i, lab in enumerate(DEFAULT_LABEL_MAP.labels)), flip_pairs=(),
                  source="t")
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value\ntrain,a.png,X1,1\n")
    res = AP.apply_corrections(root, fix, tmp_path / "new", label_map=lm)
    assert [(e["label"], e["new"]) for e in res.changes if e["change"] == "set"] == [("X1", 1)]


def test_table_corrections_more_cells(tmp_path):
    p = _csv(tmp_path / "c.csv", "split,file_name,label,value,action,sha256\n"
             "val,a.jpg,A1,1,  ,\n"
             "val,b.jpg,,,drop,AB\n")
    assert read_table_corrections(p) == [
        Correction("val", "a.jpg", "set", 1, 1, f"{p}: row 1 (line 2)", None),
        Correction("val", "b.jpg", "drop", None, None, f"{p}: row 2 (line 3)", "ab")]
    for row, msg in (("dev,a.jpg,A1,1,,", "split 'dev' is not one of train, val, test"),
                     ("val,a.jpg,Q1,1,,", "unknown label 'Q1'; use a code (A0..A3, R0..R20) "
                      "or a label name such as 'stop'")):
        p.write_text(f"split,file_name,label,value,action,sha256\n{row}\n")
        with pytest.raises(CorrectionError) as e:
            read_table_corrections(p)
        assert str(e.value) == f"{p}: row 1 (line 2): {msg}"


def test_plan_changes_goes_on_after_a_drop():
    recs = [rec("val", "a.jpg"), rec("val", "b.jpg")]
    out, log = plan_changes(recs, [_c("val", "a.jpg", "drop", None, None, "f:1"),
                                   _c("val", "b.jpg", "set", 3, 1, "f:2")])
    assert [(r.file_name, r.actions) for r in out["val"]] == [("b.jpg", [1, 0, 0, 1])]
    assert [e["change"] for e in log] == ["drop", "set"]


def test_refuse_an_out_inside_the_image_folder_whose_data_leads_elsewhere(tmp_path):
    img = tmp_path / "root" / "data"
    (img / "sub").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (img / "sub" / "data").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(ConfigError, match="would write into the source dataset"):
        AP._refuse_source_folders(img / "sub", img, tmp_path / "root")


def test_read_corrections_passes_the_label_map(tmp_path):
    from bddoia_tools.labels import Label, LabelMap

    labs = [Label(i, f"X{i}", f"n{i}", lab.group) for i, lab in enumerate(DEFAULT_LABEL_MAP.labels)]
    lm = LabelMap(tuple(labs), flip_pairs=(), source="t")
    t = _csv(tmp_path / "t.csv", "split,file_name,label,value\nval,a.jpg,X2,1\n")
    assert [(c.label, c.value) for c in read_corrections(t, lm)] == [(2, 1)]
    ls = _ls(tmp_path, [_task({"split": "val", "file_name": "a.jpg"},
                              _ann(_choice("actions", "n3"), _choice("explanations", "n24")))])
    got = read_corrections(ls, lm)
    assert [c.label for c in got if c.value] == [3, 24]


def test_an_image_folder_of_out_linked_into_the_source_is_refused_naming_the_record(tmp_path):
    from bddoia_tools.safe_paths import UnsafePathError

    w = tmp_path / "w"
    root = _copy(w / "root", tmp_path / "secret.png")
    (w / "data").mkdir()
    (w / "data" / "sub").symlink_to(root / "data", target_is_directory=True)  # no c.png there
    fix = _csv(tmp_path / "fix.csv", "split,file_name,label,value\ntrain,a.png,A1,1\n")
    with pytest.raises(UnsafePathError) as e:
        AP.apply_corrections(root, fix, w, force=True)
    assert str(e.value) == (
        f"train_25k_images_actions.json:images[1] (train/sub/c.png): "
        f"{w / 'data' / 'sub' / 'c.png'} lies inside the source folder {root / 'data'}; writing "
        "there would replace a source file — choose another output folder")
    assert (root / "data" / "sub" / "c.png").read_bytes() == b"sub/c.png"
    assert not (root / "data" / "c.png").exists()
