"""The audit database and `bddoia query`: views, read-only access, refusals, canned queries."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from test_audit import config, fake_predictor, fake_scorer_factory, make_audit_fixture

from bddoia_tools.cli import cli
from bddoia_tools.labels import DEFAULT_LABEL_MAP
from bddoia_tools.pipelines import audit as A
from bddoia_tools.reports import db as D
from bddoia_tools.schema import SPLITS


@pytest.fixture(scope="module")
def audit_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("q")
    make_audit_fixture(root)
    A.run_audit(config(root), predictor=fake_predictor, scorer_factory=fake_scorer_factory)
    D.build_database(root / "audit")  # the composer's step (bddoia audit does the same)
    return root / "audit"


def test_views_open_read_only_from_another_cwd(audit_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # views hold absolute paths
    con = duckdb.connect(str(audit_dir / "audit.duckdb"), read_only=True)
    names = {r[0] for r in
             con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
    assert set(A.TABLES) | {"manifest", "splits", "labels", "image_scores_manifest",
                            "ambiguity_manifest", "label_scores_named", "audit_info"} <= names
    assert con.execute("SELECT count(*) FROM label_scores").fetchone()[0] == 36 * 25
    # the manifest join: the rule-violation image carries the clean step's issue
    issues = con.execute("SELECT issues FROM image_scores_manifest WHERE file_name = "
                         "'train0004.png'").fetchone()[0]
    assert issues == ["inconsistent_labels"]
    with pytest.raises(duckdb.Error, match="read-only"):
        con.execute("CREATE TABLE x (a INTEGER)")
    con.close()


#: Canned queries over tables only a cross-fitted audit fills (this fixture is not one); they are
#: run on a `--folds` audit in tests/test_crossfit.py.
NEEDS_FOLDS = {"training_dynamics_hard"}


@pytest.mark.parametrize("name", sorted(set(D.canned_queries()) - NEEDS_FOLDS))
def test_every_canned_query_returns_rows(audit_dir, name):
    sql = D.canned_queries()[name].read_text()
    df = D.run_query(audit_dir, sql)
    assert len(df) > 0
    # and the plain-duckdb way (`duckdb AUDIT/audit.duckdb < reports/sql/NAME.sql`)
    con = duckdb.connect(str(audit_dir / "audit.duckdb"), read_only=True)
    assert len(con.execute(sql).fetchall()) == len(df)
    con.close()


def test_canned_query_numbers(audit_dir):
    rw = D.run_query(audit_dir, D.canned_queries()["reweighting_summary"].read_text())
    total = rw[rw["rule"] == "ALL"].iloc[0]
    assert (int(total["n"]), float(total["mean_weight"])) == (16, 1.0)
    leak = D.run_query(audit_dir, D.canned_queries()["leakage_check"].read_text())
    assert list(leak["status"]) == ["ok"] * 4
    assert list(leak["shared"]) == ["dup_group", "file_name", "sha256", "source_video_id"]


def _binned(values: pd.Series) -> pd.Series:
    """The canned queries' 10 equal bins on [0, 1] (1.0 goes to the last)."""
    return np.minimum(np.floor(values * 10), 9).astype(int)


def test_error_rate_by_u_against_a_hand_computation(audit_dir):
    """Recomputed from the label_scores Parquet with pandas: per split, label and u bin, the
    entries and the share of them the model got wrong (not right)."""
    ls = pq.read_table(audit_dir / "label_scores").to_pandas()
    ls["u_bin"] = _binned(ls["u"])
    want = (ls.assign(wrong=~ls["correct"]).groupby(["split", "label", "u_bin"])
            .agg(n=("wrong", "size"), error_rate=("wrong", "mean")).reset_index())
    order = {s: k for k, s in enumerate(SPLITS)}
    index = {c: k for k, c in enumerate(DEFAULT_LABEL_MAP.codes)}
    want = want.sort_values(["split", "label", "u_bin"], key=lambda c: c.map(
        order if c.name == "split" else index if c.name == "label" else lambda b: b))
    # errors exist, and no bin sits at 1/2 (where an accuracy would read the same)
    assert (want["error_rate"] > 0).any() and (want["error_rate"] != 0.5).all()
    got = D.run_query(audit_dir, D.canned_queries()["error_rate_by_u"].read_text())
    key = ["split", "label", "u_bin"]
    assert got[key].values.tolist() == want[key].values.tolist()
    assert list(got["label_index"]) == [index[c] for c in want["label"]]
    assert list(got["n"]) == list(want["n"])
    np.testing.assert_allclose(got["error_rate"], want["error_rate"].round(4), atol=1e-12)
    np.testing.assert_allclose(got["u_lo"], want["u_bin"] / 10)
    np.testing.assert_allclose(got["u_hi"], (want["u_bin"] + 1) / 10)


def test_uncertainty_histograms_against_a_hand_computation(audit_dir):
    ls = pq.read_table(audit_dir / "label_scores").to_pandas()
    im = pq.read_table(audit_dir / "image_scores").to_pandas()
    got = D.run_query(audit_dir, D.canned_queries()["uncertainty_histograms"].read_text())
    for level, frame, metric, col in (("label", ls, "u", "u"), ("label", ls, "entropy", "entropy"),
                                      ("image", im, "u_score", "u_score"),
                                      ("image", im, "h_score", "h_score")):
        for split, part in frame.groupby("split"):
            counts = _binned(part[col]).value_counts().sort_index()
            rows = got[(got["split"] == split) & (got["level"] == level)
                       & (got["metric"] == metric)]
            assert list(rows["bin"]) == list(counts.index), (split, metric)
            assert list(rows["n"]) == list(counts), (split, metric)
            np.testing.assert_allclose(rows["share"], (counts / counts.sum()).round(4))


@pytest.mark.parametrize("sql", [
    "INSERT INTO labels VALUES (99, 'X', 'x', 'action', true)",
    "UPDATE labels SET name = 'x'",
    "DELETE FROM labels",
    "CREATE TABLE t (a INTEGER)",
    "DROP VIEW ambiguity",
    "ATTACH 'other.duckdb' AS o",
    "INSTALL httpfs",
    "LOAD httpfs",
    "COPY labels TO 'out.csv'",
    "PRAGMA enable_profiling",
    "PRAGMA threads = 1",
    "SET threads = 1",
    "SELECT 1; DROP VIEW ambiguity",
])
def test_query_refuses_writes(audit_dir, sql):
    r = CliRunner().invoke(cli, ["query", str(audit_dir), sql])
    assert r.exit_code == 1, r.output
    assert r.output.startswith("Error: refused: ")
    assert "read-only" in r.output


def test_query_sandbox_blocks_other_files(audit_dir):
    with pytest.raises(D.ManifestError, match="disabled by configuration"):
        D.run_query(audit_dir, "SELECT * FROM read_csv('/etc/hostname')")


def test_parameters_are_bound_not_formatted(audit_dir):
    df = D.run_query(audit_dir, "SELECT count(*) AS n FROM ambiguity WHERE kind = $k",
                     {"k": "rule_violation"})
    assert int(df["n"][0]) == 1
    evil = D.run_query(audit_dir, "SELECT count(*) AS n FROM labels WHERE label = $k",
                       {"k": "A0'; DROP VIEW ambiguity; --"})
    assert int(evil["n"][0]) == 0
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "SELECT label FROM labels WHERE "
                                 "label_index = $i", "--param", "i=3", "--format", "csv"])
    assert r.exit_code == 0 and r.output == "label\nA3\n"


def test_cli_canned_name_list_and_errors(audit_dir, tmp_path):
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "--list"])
    assert r.exit_code == 0 and "leakage_check" in r.output
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "leakage_check"])
    assert r.exit_code == 0 and "source_video_id" in r.output
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "no_such_query"])
    assert r.exit_code == 1 and "neither SQL nor a canned query" in r.output
    r = CliRunner().invoke(cli, ["query", str(tmp_path), "SELECT 1"])
    assert r.exit_code == 1 and "audit database not found" in r.output
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "SELECT nope FROM labels"])
    assert r.exit_code == 1 and r.output.startswith("Error: query failed: Binder Error")
    assert "Candidate bindings" in r.output  # DuckDB's second line, which names real columns
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "SELECT * FROM reweightin"])
    assert r.exit_code == 1 and r.output.startswith("Error: query failed: Catalog Error")
    tables = r.output.split("tables and views: ", 1)[1].strip().split(", ")
    assert {"reweighting", "label_scores", "manifest"} <= set(tables)


def test_rebuild_db_after_move(audit_dir, tmp_path):
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(audit_dir, moved)
    # a copy's views still name the original folder, which the sandbox does not open: the
    # error says why and how to fix it
    r = CliRunner().invoke(cli, ["query", str(moved), "SELECT count(*) FROM label_scores"])
    assert r.exit_code == 1 and "Permission Error" in r.output, r.output
    assert f"was copied or moved: `bddoia query {moved} --rebuild-db`" in r.output
    r = CliRunner().invoke(cli, ["query", str(moved), "SELECT count(*) AS n FROM splits"])
    assert r.exit_code == 0, r.output  # the views of the copy still read the original's tables
    assert (f"note: {moved / 'audit.duckdb'} was built in {audit_dir.resolve()}; its manifest "
            f"and splits views read the files there: `bddoia query {moved} --rebuild-db`"
            in r.output)
    r = CliRunner().invoke(cli, ["query", str(moved), "--rebuild-db"])
    assert r.exit_code == 0, r.output
    info = dict(D.run_query(moved, "SELECT key, value FROM audit_info").values.tolist())
    assert info["audit_dir"] == str(moved.resolve())
    # the audit alone moved: its inputs stay where the audit recorded them, and it says so
    src = audit_dir.parent
    assert f"manifest: {src / 'manifest.parquet'}; split tables: {src / 'splits'}" in r.output
    r = CliRunner().invoke(cli, ["audit", "--rebuild-db", "--out", str(moved)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["query", str(moved), "SELECT count(*) AS n FROM splits"])
    assert r.exit_code == 0 and "note:" not in r.output
    r = CliRunner().invoke(cli, ["query", str(moved / "audit.duckdb"), "--rebuild-db"])
    assert r.exit_code == 0 and f"Rebuilt {moved / 'audit.duckdb'};" in r.output


def test_rebuild_db_of_a_moved_tree_links_the_moved_inputs(audit_dir, tmp_path):
    """A whole tree (manifest, splits/, audit/) copied elsewhere: one rebuild points every view
    at the copy's own files, so the original may go."""
    import shutil

    new = tmp_path / "elsewhere" / "out"
    shutil.copytree(audit_dir.parent, new)
    r = CliRunner().invoke(cli, ["query", str(new / "audit"), "--rebuild-db",
                                 "SELECT count(*) AS n FROM splits", "--format", "csv"])
    assert r.exit_code == 0, r.output
    assert (f"manifest: {new / 'manifest.parquet'}; split tables: {new / 'splits'}"
            in r.output)
    assert "n\n36\n" in r.output
    info = dict(D.run_query(new / "audit", "SELECT key, value FROM audit_info").values.tolist())
    assert (info["manifest"], info["splits_dir"]) == (str(new / "manifest.parquet"),
                                                      str(new / "splits"))


def test_rebuild_db_honours_manifest_and_splits_dir(audit_dir, tmp_path):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(audit_dir.parent / "splits", other / "splits")
    shutil.copy2(audit_dir.parent / "manifest.parquet", other / "manifest.parquet")
    audit = tmp_path / "audit"
    shutil.copytree(audit_dir, audit)
    r = CliRunner().invoke(cli, ["query", str(audit), "--splits-dir", str(other / "splits")])
    assert r.exit_code == 2 and "give --rebuild-db too" in r.output
    for args in (["--splits-dir", str(other / "splits")],  # the manifest beside the splits
                 ["--manifest", str(other / "manifest.parquet"), "--splits-dir",
                  str(other / "splits")]):
        r = CliRunner().invoke(cli, ["query", str(audit), "--rebuild-db", *args])
        assert r.exit_code == 0, r.output
        assert (f"manifest: {other / 'manifest.parquet'}; split tables: {other / 'splits'}"
                in r.output)
    got = D.run_query(audit, "SELECT count(*) AS n FROM manifest WHERE keep")
    assert int(got["n"][0]) == 36
    # audit --rebuild-db takes the same inputs (its --manifest and SPLITS_DIR)
    D.build_database(audit)
    r = CliRunner().invoke(cli, ["audit", "--rebuild-db", "--out", str(audit), "--manifest",
                                 str(other / "manifest.parquet"), str(other / "splits")])
    assert r.exit_code == 0, r.output
    assert D.recorded_inputs(audit) == {"audit_dir": str(audit.resolve()),
                                        "manifest": str(other / "manifest.parquet"),
                                        "splits_dir": str(other / "splits")}


def test_query_never_imports_torch(audit_dir):
    code = ("import sys; from bddoia_tools.cli import main; sys.argv = ['bddoia', 'query', "
            f"{str(audit_dir)!r}, 'SELECT 1 AS one'];\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "assert 'torch' not in sys.modules, 'torch imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).parent)},
                       cwd=audit_dir)  # not the checkout: its bddoia_tools/ would shadow an install
    assert r.returncode == 0, r.stderr
    assert "one" in r.stdout


# ----------------------------------------------------------------------------- the sandbox: a tampered audit


def _tampered_copy(audit_dir: Path, tmp_path: Path, info: dict[str, str]) -> Path:
    """A copy of the audit whose audit_info points wherever an attacker likes."""
    import shutil

    evil = tmp_path / "evil"
    shutil.copytree(audit_dir, evil)
    con = duckdb.connect(str(evil / "audit.duckdb"))
    for k, v in info.items():
        con.execute("UPDATE audit_info SET value = ? WHERE key = ?", [v, k])
    con.close()
    return evil


@pytest.mark.parametrize("info", [{"audit_dir": "/"}, {"splits_dir": "/etc"},
                                  {"manifest": "/etc/hostname"}, {"manifest": "/manifest.parquet"}])
def test_tampered_audit_info_does_not_widen_the_sandbox(audit_dir, tmp_path, info):
    evil = _tampered_copy(audit_dir, tmp_path, info)
    with pytest.raises(D.ManifestError, match="disabled by configuration"):
        D.run_query(evil, "SELECT * FROM read_text('/etc/hostname')")
    # the audit's own tables still work
    assert int(D.run_query(evil, "SELECT count(*) AS n FROM labels")["n"][0]) == 25


def test_manifest_and_splits_views_read_only_bddoia_tables(audit_dir):
    dirs, files = D.sandbox_paths(audit_dir / "audit.duckdb", dict(D.run_query(
        audit_dir, "SELECT key, value FROM audit_info").values.tolist()))
    assert dirs == [str(audit_dir.resolve()) + "/"]
    assert all(f.endswith(".parquet") for f in files)
    n = D.run_query(audit_dir, "SELECT count(*) AS n FROM splits")["n"][0]
    assert int(n) > 0


def test_duckdb_temp_folder_is_not_readable(audit_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".tmp").mkdir()
    (tmp_path / ".tmp" / "secret.csv").write_text("a\n1\n")
    with pytest.raises(D.ManifestError, match="disabled by configuration"):
        D.run_query(audit_dir, "SELECT * FROM read_csv('.tmp/secret.csv')")


def test_runaway_query_hits_the_timeout_and_the_memory_limit(audit_dir):
    import time

    t = time.perf_counter()
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "--timeout", "1", "SELECT count(*) "
                                 "FROM range(100000000) a, range(100000000) b WHERE a.range "
                                 "+ b.range = -1"])
    assert r.exit_code == 1 and "interrupted after 1 s" in r.output
    assert time.perf_counter() - t < 30
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "--memory-limit", "20MB",
                                 "SELECT list(range) FROM range(50000000)"])
    assert r.exit_code == 1 and "raise --memory-limit" in r.output, r.output
    r = CliRunner().invoke(cli, ["query", str(audit_dir), "--memory-limit", "lots", "SELECT 1"])
    assert r.exit_code == 1 and "--memory-limit 'lots'" in r.output


_ODD = ("SELECT '00000000-0000-0000-0000-000000000001'::UUID AS u, '0101'::BIT AS b, "
        "'infinity'::TIMESTAMPTZ AS t, '\\xAA\\xBB'::BLOB AS bl, 'nan'::DOUBLE AS f, "
        "1.5::DECIMAL(10, 2) AS d, [1, 2] AS l")


def test_every_output_format_renders_odd_types(audit_dir):
    import json

    for fmt in ("json", "csv", "table"):
        r = CliRunner().invoke(cli, ["query", str(audit_dir), _ODD, "--format", fmt])
        assert r.exit_code == 0, r.output
        assert "00000000-0000-0000-0000-000000000001" in r.output and "xAA" in r.output
    r = CliRunner().invoke(cli, ["query", str(audit_dir), _ODD, "--format", "json"])
    row = json.loads(r.stdout)[0]
    assert row["b"] == "0101" and row["f"] is None and row["d"] in ("1.50", 1.5)
    assert row["bl"] == "\\xAA\\xBB"
    assert row["l"] == [1, 2] and row["t"] == "infinity"


def test_database_without_audit_info_is_an_error(tmp_path):
    con = duckdb.connect(str(tmp_path / "audit.duckdb"))
    con.execute("CREATE TABLE x AS SELECT 1 AS a")
    con.close()
    r = CliRunner().invoke(cli, ["query", str(tmp_path), "SELECT * FROM x"])
    assert r.exit_code == 1 and "no audit_info table" in r.output
