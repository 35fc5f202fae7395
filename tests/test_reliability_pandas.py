"""Placeholder records (no file name, no video) flow through reader, clean and splits
under pandas 2 (missing string = None) and pandas 3 (missing string = NaN) alike."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from bddoia_tools.clean import shared_videos
from bddoia_tools.cli import cli
from bddoia_tools.tables import is_missing, read_table


@pytest.mark.parametrize(
    ("value", "missing"),
    [
        (None, True), (pd.NA, True), (pd.NaT, True), (float("nan"), True), (np.float64("nan"), True),
        ("", False), ("nan", False), (0, False), (0.0, False), (math.inf, False), ([], False),
    ],
)
def test_is_missing(value, missing):
    assert is_missing(value) is missing


@pytest.mark.parametrize("hole", [None, float("nan"), pd.NA])
def test_shared_videos_skips_every_spelling_of_missing(hole):
    m = pd.DataFrame({"source_video_id": ["v1", hole, "v1", "v2", hole],
                      "split": ["train", "train", "test", "val", "test"]})
    assert shared_videos(m) == [{"source_video_id": "v1", "splits": ["train", "test"],
                                 "records": 2}]


def _placeholder_dataset(root):
    """A 40-image synth copy whose train file gains the three placeholder kinds."""
    res = CliRunner().invoke(cli, ["synth", str(root), "--n", "40", "--size", "160x90",
                                   "--no-defects", "--workers", "1"])
    assert res.exit_code == 0, res.output
    p = root / "train_25k_images_actions.json"
    d = json.loads(p.read_text())
    d["images"] += [{"id": 900}, "not an object"]  # entry without file_name; non-object row
    d["annotations"] += [{"id": 901, "category": [1, 0, 0, 0]},  # orphan annotation
                         {"id": 900, "category": [1, 0, 0, 0]}]
    p.write_text(json.dumps(d))
    return root


def test_clean_and_splits_run_on_placeholder_records(tmp_path):
    root = _placeholder_dataset(tmp_path / "ds")
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["clean", str(root), "--out", str(out), "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output
    m = read_table(out / "manifest.parquet")
    assert len(m) == 43  # 40 images + 3 placeholder records, none lost
    holes = m[m["source"].str.contains(r"images\[3[12]\]|annotations\[31\]", regex=True)]
    assert len(holes) == 3
    assert holes["source_video_id"].map(is_missing).all()
    assert (~holes["keep"]).all()
    assert all("invalid_annotation" in iss for iss in holes["issues"])
    report = json.loads((out / "clean_report.json").read_text())
    assert report["records"] == 43 and report["kept"] == 38  # and 2 near-dup video frames
    assert report["shared_source_videos"]["count"] == 0

    res = CliRunner().invoke(cli, ["splits", str(out)])
    assert res.exit_code == 0, res.output
    n = sum(len(read_table(out / "splits" / f"{s}.parquet")) for s in ("train", "val", "test"))
    assert n == 38
