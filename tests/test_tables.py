"""Atomic, deterministic Parquet/JSON writing with provenance."""

import pandas as pd
import pytest

from bddoia_tools.errors import ManifestError, OutputExistsError
from bddoia_tools.tables import (
    ensure_writable,
    provenance,
    read_parquet_meta,
    read_table,
    write_json_atomic,
    write_parquet,
)


def test_parquet_is_deterministic_and_carries_provenance(tmp_path):
    df = pd.DataFrame({"a": [1, 2], "b": ["x", "y"]})
    meta = provenance("test", {"k": 1}, "abc")
    write_parquet(tmp_path / "t1.parquet", df, meta)
    write_parquet(tmp_path / "t2.parquet", df, meta)
    assert (tmp_path / "t1.parquet").read_bytes() == (tmp_path / "t2.parquet").read_bytes()
    assert read_parquet_meta(tmp_path / "t1.parquet")["config"] == {"k": 1}
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_failed_write_leaves_nothing(tmp_path):
    class Boom:
        pass

    with pytest.raises(TypeError):
        write_json_atomic(tmp_path / "x.json", {"a": Boom()})
    assert list(tmp_path.iterdir()) == []


def test_read_table_errors(tmp_path):
    with pytest.raises(ManifestError, match="not found"):
        read_table(tmp_path / "m.parquet", "manifest")
    (tmp_path / "bad.parquet").write_bytes(b"nope")
    with pytest.raises(ManifestError, match="cannot read manifest"):
        read_table(tmp_path / "bad.parquet", "manifest")
    write_parquet(tmp_path / "m.parquet", pd.DataFrame({"a": [1]}))
    with pytest.raises(ManifestError, match=r"lacks columns \['keep'\]"):
        read_table(tmp_path / "m.parquet", "manifest", columns=["a", "keep"])


def test_ensure_writable(tmp_path):
    (tmp_path / "o").mkdir()
    with pytest.raises(OutputExistsError, match="--force"):
        ensure_writable(tmp_path / "o", force=False)
    assert ensure_writable(tmp_path / "o", force=True) == tmp_path / "o"


def test_outputs_have_normal_permissions(tmp_path):
    import os

    write_json_atomic(tmp_path / "x.json", {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "x.json").stat().st_mode & 0o777 == 0o666 & ~mask
