"""Exact values for `bddoia splits` (bddoia_tools/splits.py) on a seven-record manifest: every
error message in full, what `load_inputs` reads (nulls, dtypes, the input hash), the leakage and
distribution documents, the split tables' columns and dtypes, the written JSON, and the small
rules (pair lookup, group ids, leak repair counts, image paths)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bddoia_tools.clean import DUPLICATES_SCHEMA, MANIFEST_SCHEMA
from bddoia_tools.errors import ConfigError, ManifestError, OutputExistsError
from bddoia_tools.labels import N_ACTIONS, N_REASONS
from bddoia_tools.schema import SPLITS
from bddoia_tools.splits import (
    DUPLICATES_COLUMNS,
    SPLIT_COLUMNS,
    SplitConfig,
    assign_groups,
    image_path,
    load_inputs,
    make_splits,
    pair_indices,
    parse_ratios,
    read_split_table,
    resolve_original,
    run_splits,
    write_outputs,
)
from bddoia_tools.tables import META_KEY, hash_files, provenance, read_parquet_meta, write_parquet

CONFIG = {"root": "/r", "images_dir": "/r/data"}
FIX = "run `bddoia clean ROOT --out {out}` first"


def row(split, name, video, keep=True, dup=None, actions=(1, 0, 0, 0), reason=0):
    """One manifest row (the schema `bddoia clean` writes); width 1280 + len(name)."""
    name_len = len(name) if name is not None else 0
    reasons = [0] * N_REASONS
    reasons[reason] = 1
    return {"split": split, "file_name": name, "image_id": 0, "source_video_id": video,
            "actions": list(actions), "reasons": reasons, "confuse": 0, "source": "s",
            "sha256": f"sha-{name}", "pixel_hash": "p", "phash": 7,
            "width": 1280 + name_len, "height": 720, "dup_group": dup, "keep": keep,
            "issues": [], "details": []}


def pair(a, b, kind="near", distance=3.0):
    return {"a_split": a[0], "a_file": a[1], "b_split": b[0], "b_file": b[1], "kind": kind,
            "distance": distance}


def seven():
    """Video a in train and val; c (train) and its dropped copy c2 (test) share dup_group 5;
    d (test) is a near duplicate (distance 4) of c; e has no video id (read from its name).
    Two pairs name records that are not in the manifest, one before the known pair."""
    rows = [row("train", "a_0.jpg", "a"), row("val", "a_1.jpg", "a", actions=(0, 1, 0, 0), reason=2),
            row("test", "b.jpg", "b"), row("train", "c.jpg", "c", dup=5),
            row("test", "c2.jpg", "c2", keep=False, dup=5), row("test", "d.jpg", "d", reason=1),
            row("val", "e.jpg", None)]
    pairs = [pair(("train", "x.jpg"), ("val", "y.jpg"), "exact", 0.0),
             pair(("test", "d.jpg"), ("train", "c.jpg"), "near", 4.0),
             pair(("val", "zz.jpg"), ("train", "c.jpg"), "exact", 1.0)]
    return rows, pairs


def write(out: Path, rows, pairs=None, config=CONFIG) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    write_parquet(out / "manifest.parquet", pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA),
                  provenance("clean", config, "h"))
    if pairs is not None:
        write_parquet(out / "duplicates.parquet",
                      pa.Table.from_pylist(pairs, schema=DUPLICATES_SCHEMA),
                      provenance("clean", config, "h"))
    return out


def write_frame(out: Path, df: pd.DataFrame, name="manifest.parquet", config=CONFIG) -> Path:
    """A table written by pandas' own types (another tool's manifest)."""
    out.mkdir(parents=True, exist_ok=True)
    write_parquet(out / name, df, provenance("clean", config, "h"))
    return out


def message(exc_info) -> str:
    return str(exc_info.value)


# ----------------------------------------------------------------------------- config


def test_config_messages_and_ratios_exact():
    with pytest.raises(ConfigError) as e:
        SplitConfig(mode="random")
    assert message(e) == "mode 'random': expected one of resplit, original"
    with pytest.raises(ConfigError) as e:
        SplitConfig(leak_policy="keep")
    assert message(e) == "leak_policy 'keep': expected one of move, drop"
    cfg = SplitConfig(ratios=[0.5, 0.25, 0.25])
    assert cfg.ratios == (0.5, 0.25, 0.25) and isinstance(cfg.ratios, tuple)
    with pytest.raises(ConfigError) as e:
        parse_ratios("a,b,c")
    assert message(e) == "ratios 'a,b,c': expected 3 comma-separated numbers such as 0.7,0.1,0.2"


# ----------------------------------------------------------------------------- load_inputs


def test_load_inputs_reads_nulls_dtypes_and_the_input_hash(tmp_path):
    rows, pairs = seven()
    rows.append(row("test", "f_1.jpg", ""))  # an empty video id is read from the name too
    rows.append({**row(None, None, None, keep=False), "sha256": None})
    pairs[0]["kind"] = None
    out = write(tmp_path / "o", rows, pairs)
    inp = load_inputs(out)
    r = inp.records
    assert r["source_video_id"].tolist()[:8] == ["a", "a", "b", "c", "c2", "d", "e", "f"]
    assert pd.isna(r["source_video_id"].iloc[8])  # no name, no video
    assert r["split"].iloc[8] is None and r["file_name"].iloc[8] is None
    assert r["sha256"].tolist() == [f"sha-{x['file_name']}" for x in rows[:8]] + [None]
    assert r["sha256"].iloc[8] is None
    assert str(r["dup_group"].dtype) == "Int64" and str(r["width"].dtype) == "Int64"
    assert r["dup_group"].tolist()[3:5] == [5, 5] and r["width"].iloc[0] == 1287
    assert inp.actions.dtype == inp.reasons.dtype == np.int8
    assert inp.actions.shape == (9, N_ACTIONS) and inp.reasons.shape == (9, N_REASONS)
    assert inp.actions[1].tolist() == [0, 1, 0, 0] and inp.reasons[1, 2] == 1
    assert inp.actions[4].tolist() == [0, 0, 0, 0]  # a dropped record's labels are zeros
    assert list(inp.pairs.columns) == list(DUPLICATES_COLUMNS)
    assert inp.pairs["kind"].iloc[0] is None and inp.pairs["kind"].iloc[1] == "near"
    assert inp.pairs["distance"].tolist() == [0.0, 4.0, 1.0]
    assert inp.manifest_path == out / "manifest.parquet"
    assert inp.duplicates_path == out / "duplicates.parquet"
    assert inp.input_hash == hash_files([out / "manifest.parquet", out / "duplicates.parquet"])
    assert (inp.root, inp.images_dir, inp.notices) == ("/r", "/r/data", [])


def test_load_inputs_without_duplicates(tmp_path):
    rows, _ = seven()
    out = write(tmp_path / "o", rows)
    inp = load_inputs(out)
    assert list(inp.pairs.columns) == list(DUPLICATES_COLUMNS) and len(inp.pairs) == 0
    assert inp.pairs["distance"].dtype == np.float64
    assert inp.duplicates_path is None
    assert inp.input_hash == hash_files([out / "manifest.parquet"])
    assert inp.notices == [f"{out / 'duplicates.parquet'} not found: near duplicates are "
                           "grouped by dup_group only"]


def test_load_inputs_reads_pairs_written_by_another_tool(tmp_path):
    rows, _ = seven()
    out = write(tmp_path / "o", rows)
    write_frame(out, pd.DataFrame({"a_split": ["test"], "a_file": ["d.jpg"], "b_split": ["train"],
                                   "b_file": ["c.jpg"], "kind": ["near"], "distance": [4],
                                   "extra": [1]}), name="duplicates.parquet")
    pairs = load_inputs(out).pairs
    assert list(pairs.columns) == list(DUPLICATES_COLUMNS)
    assert pairs["distance"].dtype == np.float64 and pairs["distance"].tolist() == [4.0]


def test_load_inputs_error_messages_exact(tmp_path):
    def fails(out: Path) -> str:
        with pytest.raises(ManifestError) as e:
            load_inputs(out)
        return message(e)

    m = tmp_path / "none" / "manifest.parquet"
    assert fails(tmp_path / "none") == f"{m}: manifest not found; {FIX.format(out=m.parent)}"
    out = write_frame(tmp_path / "cols", pd.DataFrame({"split": ["train"], "file_name": ["a"]}))
    m = out / "manifest.parquet"
    assert fails(out) == (
        f"{m}: manifest lacks columns ['source_video_id', 'actions', 'reasons', 'sha256', "
        "'width', 'height', 'dup_group', 'keep']; it was not written by this version of "
        f"`bddoia clean`; {FIX.format(out=out)}")
    out = write(tmp_path / "empty", [])
    m = out / "manifest.parquet"
    assert fails(out) == (f"{m}: manifest has no records; {FIX.format(out=out)} on a dataset "
                          "folder that holds annotation files")
    rows, _ = seven()
    for name, meta in (("nometa", None), ("list", b"[1]"), ("strcfg", b'{"config": "x"}'),
                       ("noimages", json.dumps({"config": {"root": "/r"}}).encode())):
        out = tmp_path / name
        out.mkdir()
        table = pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA)
        if meta is not None:
            table = table.replace_schema_metadata({META_KEY: meta})
        pq.write_table(table, out / "manifest.parquet")
        assert fails(out) == (
            f"{out / 'manifest.parquet'}: metadata lacks config.root / config.images_dir "
            f"(needed for image paths); {FIX.format(out=out)}"), name
    out = tmp_path / "badmeta"
    out.mkdir()
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA)
                   .replace_schema_metadata({META_KEY: b"{bad"}), out / "manifest.parquet")
    try:
        json.loads("{bad")
    except ValueError as exc:
        why = str(exc)
    assert fails(out) == (f"{out / 'manifest.parquet'}: unreadable metadata ({why}); "
                          f"{FIX.format(out=out)}")


def test_records_error_messages_exact(tmp_path):
    rows, _ = seven()

    def fails(name: str, rows=None, df=None) -> tuple[str, Path]:
        out = tmp_path / name
        if df is not None:
            write_frame(out, df)
        else:
            write(out, rows)
        with pytest.raises(ManifestError) as e:
            load_inputs(out)
        return message(e), out / "manifest.parquet"

    df = pd.DataFrame(rows)
    text, m = fails("nullkeep", df=df.assign(keep=[True, None, True, True, False, True, True]))
    assert text == f"{m}: column `keep` has nulls; {FIX.format(out=m.parent)}"
    text, m = fails("split", [*rows, row("dev", "z.jpg", "z"), row("holdout", "y.jpg", "y")])
    assert text == (f"{m}: kept records have unknown splits ['dev', 'holdout']; expected "
                    "train, val, test")
    text, m = fails("noname", [*rows, row("train", None, "z")])
    assert text == f"{m}: a kept record has no file_name; {FIX.format(out=m.parent)}"
    text, m = fails("twice", [*rows, row("val", "b.jpg", "b"), row("test", "a_0.jpg", "a")])
    assert text == (f"{m}: 2 file names are kept more than once (e.g. 'b.jpg'); one image must "
                    "be kept once; re-run `bddoia clean`")
    text, m = fails("dupgroup", df=df.assign(dup_group=["x", None, None, "5", "5", None, None]))
    assert text.startswith(f"{m}: column `dup_group` is not integer (")
    bad = [*rows[:2], {**rows[2], "reasons": [1] * (N_REASONS - 1)}, *rows[3:]]
    text, m = fails("reasons", bad)
    assert text == (f"{m}: kept record test/b.jpg has invalid reasons {[1] * (N_REASONS - 1)!r} "
                    f"(expected {N_REASONS} values of 0/1); the manifest is inconsistent; "
                    "re-run `bddoia clean`")
    boolean = df.assign(actions=[[True, False, False, False]] * len(df))
    text, m = fails("bool", df=boolean)
    assert text.startswith(f"{m}: kept record train/a_0.jpg has invalid actions ")


def test_read_pairs_error_messages_exact(tmp_path):
    rows, _ = seven()
    out = write(tmp_path / "o", rows)
    write_frame(out, pd.DataFrame({"a_split": ["test"], "a_file": ["d.jpg"]}),
                name="duplicates.parquet")
    d = out / "duplicates.parquet"
    with pytest.raises(ManifestError) as e:
        load_inputs(out)
    assert message(e) == (f"{d}: duplicate pairs lack columns ['b_split', 'b_file', 'kind', "
                          f"'distance']; {FIX.format(out=out)}")
    d.write_bytes(b"not parquet")
    with pytest.raises(ManifestError) as e:
        load_inputs(out)
    assert message(e).startswith(f"{d}: cannot read duplicate pairs as Parquet (")


# ----------------------------------------------------------------------------- the small rules


def test_pair_indices_names_the_kept_record_of_a_repeated_key():
    records = pd.DataFrame({"split": ["train", "train", "val", "val", "test", "test"],
                            "file_name": ["a", "a", "b", "b", "c", "c"],
                            "keep": [False, True, True, False, False, False]})
    pairs = pd.DataFrame({"a_split": ["train", "train", "val", "test"],
                          "a_file": ["nope", "a", "nope", "c"],
                          "b_split": ["val", "val", "val", "train"],
                          "b_file": ["b", "b", "gone", "a"]})
    idx, unknown = pair_indices(records, pairs)
    # a: the later, kept row; b: the earlier, kept row; c: both dropped, the first row
    assert idx.tolist() == [[1, 2], [4, 1]] and unknown == 2
    idx, unknown = pair_indices(records, pairs.iloc[[0]])
    assert idx.dtype == np.int64 and idx.shape == (0, 2) and unknown == 1


def test_assign_groups_is_an_object_array_of_the_smallest_video():
    records = pd.DataFrame({"source_video_id": ["v2", "v1", "v3"], "dup_group": [7, 7, None],
                            "keep": [True, True, True]})
    groups = assign_groups(records, np.zeros((0, 2), np.int64))
    assert groups.dtype == object and groups.tolist() == ["v1", "v1", "v3"]


def test_resolve_original_counts_each_member_once():
    out, repaired = resolve_original(["g", "g", "g", "h"], ["train", "val", "val", "test"], "move")
    assert out == ["val", "val", "val", "test"]
    assert repaired == [{"group_id": "g", "splits": {"train": 1, "val": 2}, "to": "val",
                         "moved": 1}]


def test_image_path_relative_images_dir_and_backslashes():
    assert image_path("/r", "data", "a.jpg") == "data/a.jpg"
    assert image_path("/r", "/r/data", "sub\\a.jpg") == "data/sub/a.jpg"


# ----------------------------------------------------------------------------- make_splits


def test_original_move_leakage_distribution_and_tables_exact(tmp_path):
    rows, pairs = seven()
    inp = load_inputs(write(tmp_path / "o", rows, pairs))
    res = make_splits(inp, SplitConfig(mode="original"))
    leak = res.leakage
    cfg = {"mode": "original", "ratios": [0.7, 0.1, 0.2], "seed": 0, "leak_policy": "move"}
    assert leak["mode"] == "original" and leak["config"] == cfg and leak["certified"] is True
    assert leak["records"] == {"kept_in_manifest": 6, "in_splits": 6, "moved_for_leakage": 2,
                               "dropped_for_leakage": 0}
    assert leak["groups"] == 4
    # the listed pair is the one the manifest holds, with its own kind and distance
    assert leak["input"]["near_duplicate_pairs"] == {"count": 1, "listed": 1, "items": [
        {"a": {"split": "train", "file_name": "c.jpg", "original_split": "train"},
         "b": {"split": "test", "file_name": "d.jpg", "original_split": "test"},
         "kind": "near", "distance": 4.0}]}
    assert leak["input"]["shared_source_videos"]["items"] == [
        {"source_video_id": "a", "splits": {"train": 1, "val": 1}}]
    assert leak["repairs"]["items"] == [
        {"group_id": "a", "splits": {"train": 1, "val": 1}, "to": "val", "moved": 1},
        {"group_id": "c", "splits": {"train": 1, "test": 1}, "to": "test", "moved": 1}]
    assert leak["dropped"] == {"count": 0, "listed": 0, "items": []}
    assert leak["duplicates_file"] == "duplicates.parquet"
    assert leak["notices"] == res.notices == [
        "2 duplicate pairs name records not in the manifest; ignored", "split train is empty"]
    assert set(leak) == {"mode", "config", "certified", "records", "groups", "input", "output",
                         "repairs", "dropped", "duplicates_file", "notices"}
    assert res.distribution["config"] == cfg and res.distribution["label_map"] == "default"
    assert res.sizes == {"train": 0, "val": 3, "test": 3}
    for s in SPLITS:
        t = res.tables[s]
        assert list(t.columns) == list(SPLIT_COLUMNS)
        assert t.dtypes.astype(str).to_dict() == {
            "split": "object", "file_name": "object", "image_path": "object",
            "source_video_id": "object", "dup_group": "Int64", "group_id": "object",
            "original_split": "object", "actions": "object", "reasons": "object",
            "sha256": "object", "width": "Int32", "height": "Int32", "weight": "float32"}, s
    test = res.tables["test"]
    assert test["file_name"].tolist() == ["b.jpg", "c.jpg", "d.jpg"]
    assert test["sha256"].tolist() == ["sha-b.jpg", "sha-c.jpg", "sha-d.jpg"]
    assert test["original_split"].tolist() == ["test", "train", "test"]
    assert test["group_id"].tolist() == ["b", "c", "c"]
    assert test["width"].tolist() == [1285, 1285, 1285]
    assert test["image_path"].tolist() == ["data/b.jpg", "data/c.jpg", "data/d.jpg"]


def test_original_drop_lists_the_dropped_records(tmp_path):
    rows, pairs = seven()
    inp = load_inputs(write(tmp_path / "o", rows, pairs))
    leak = make_splits(inp, SplitConfig(mode="original", leak_policy="drop")).leakage
    assert leak["records"] == {"kept_in_manifest": 6, "in_splits": 4, "moved_for_leakage": 0,
                               "dropped_for_leakage": 2}
    assert leak["dropped"]["items"] == [
        {"split": "train", "file_name": "a_0.jpg", "group_id": "a"},
        {"split": "train", "file_name": "c.jpg", "group_id": "c"}]


def test_resplit_without_duplicates_file(tmp_path):
    rows, _ = seven()
    inp = load_inputs(write(tmp_path / "o", rows))
    leak = make_splits(inp, SplitConfig(seed=1)).leakage
    assert leak["duplicates_file"] is None and leak["repairs"]["count"] == 0
    assert leak["records"]["moved_for_leakage"] == 0


# ----------------------------------------------------------------------------- outputs


def test_written_documents_carry_the_input_hash_and_refuse_to_clobber(tmp_path):
    rows, pairs = seven()
    out = write(tmp_path / "o", rows, pairs)
    res = run_splits(out, SplitConfig(mode="original"))
    inp = load_inputs(out)
    for name in ("leakage.json", "distribution.json"):
        assert json.loads((out / "splits" / name).read_text())["input_hash"] == inp.input_hash
    meta = read_parquet_meta(out / "splits" / "test.parquet")
    assert meta["input_hash"] == inp.input_hash and meta["command"] == "splits"
    assert meta["config"] == {"root": "/r", "images_dir": "/r/data", **res.config.to_dict()}
    with pytest.raises(OutputExistsError):
        write_outputs(out, inp, res)
    run_splits(out, SplitConfig(mode="original"), force=True)  # its own files: replaced
    assert read_split_table(out / "splits", "val")["file_name"].tolist() == [
        "a_0.jpg", "a_1.jpg", "e.jpg"]


def test_a_file_in_place_of_the_splits_folder(tmp_path):
    rows, _ = seven()
    out = write(tmp_path / "o", rows)
    (out / "splits").write_text("x")
    with pytest.raises(OutputExistsError) as e:
        run_splits(out)
    assert message(e) == f"{out / 'splits'} exists and is not a folder; move it or choose another OUT"


def test_read_split_table_messages_exact(tmp_path):
    with pytest.raises(ManifestError) as e:
        read_split_table(tmp_path, "dev")
    assert message(e) == "unknown split 'dev'; splits are train, val, test"
    write_frame(tmp_path, pd.DataFrame({"split": ["val"], "file_name": ["a.jpg"]}),
                name="val.parquet")
    with pytest.raises(ManifestError) as e:
        read_split_table(tmp_path, "val")
    missing = [c for c in SPLIT_COLUMNS if c not in ("split", "file_name")]
    assert message(e) == (f"{tmp_path / 'val.parquet'}: split table lacks columns {missing}; it "
                          "was written by another tool or version")


def test_run_splits_checks_and_locks_as_the_splits_command(tmp_path, monkeypatch):
    import bddoia_tools.splits as splits_module

    seen = []
    real_lock, real_check = splits_module.output_lock, splits_module.check_out

    def lock(out, command):
        seen.append(("lock", command))
        return real_lock(out, command)

    def check(out, **kw):
        seen.append(("check", kw["command"]))
        return real_check(out, **kw)

    monkeypatch.setattr(splits_module, "output_lock", lock)
    monkeypatch.setattr(splits_module, "check_out", check)
    rows, _ = seven()
    run_splits(write(tmp_path / "o", rows))
    assert seen == [("check", "splits"), ("lock", "splits")]


def test_a_splits_link_leading_out_of_out_is_refused(tmp_path):
    from bddoia_tools.safe_paths import UnsafePathError

    rows, _ = seven()
    out = write(tmp_path / "o", rows)
    (tmp_path / "elsewhere").mkdir()
    (out / "splits").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UnsafePathError) as e:
        run_splits(out)
    assert message(e) == (f"{out}: entry 'splits' resolves outside {out} (to "
                          f"{tmp_path / 'elsewhere'}); it is never followed — remove the link "
                          f"{out / 'splits'} or choose another OUT")
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_a_video_id_is_kept_and_missing_labels_are_named(tmp_path):
    rows, _ = seven()
    inp = load_inputs(write(tmp_path / "o", [*rows, row("test", "x_3.jpg", "clip-9")]))
    assert inp.records["source_video_id"].iloc[7] == "clip-9"  # not read from the name
    df = pd.DataFrame(rows)
    df["actions"] = [None, *df["actions"].iloc[1:]]
    out = write_frame(tmp_path / "none", df)
    with pytest.raises(ManifestError) as e:
        load_inputs(out)
    assert message(e) == (f"{out / 'manifest.parquet'}: kept record train/a_0.jpg has invalid "
                          f"actions None (expected {N_ACTIONS} values of 0/1); the manifest is "
                          "inconsistent; re-run `bddoia clean`")
