"""A partial audit never looks complete: each shard's files are one output with a
commit marker (``AUDIT/.bddoia-audit-part-<i>-of-<n>.json``, bddoia_tools.outputs); the database
records ``complete = false`` and which shards are missing, and `audit`, `audit --rebuild-db`,
`query` and `report` say so."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import pytest
from click.testing import CliRunner
from test_audit import config, fake_predictor, fake_scorer_factory, make_audit_fixture

from bddoia_tools.atomic import host_tag
from bddoia_tools.cli import cli
from bddoia_tools.errors import ManifestError
from bddoia_tools.outputs import read_marker
from bddoia_tools.pipelines import audit as A
from bddoia_tools.pipelines.audit import run as R
from bddoia_tools.reports.db import build_database, incomplete_notice


def _info(audit: Path) -> dict[str, str]:
    con = duckdb.connect(str(audit / "audit.duckdb"), read_only=True)
    try:
        return dict(con.execute("SELECT key, value FROM audit_info").fetchall())
    finally:
        con.close()


def _run(root: Path, out: Path, shard: tuple[int, int]) -> None:
    A.run_audit(config(root, out=out, shard=shard), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("ac")
    make_audit_fixture(r)
    return r


def test_each_shard_commits_a_marker_listing_its_files(root, tmp_path):
    out = tmp_path / "a"
    _run(root, out, (1, 3))
    doc = read_marker(out, "audit-part-1-of-3")
    assert doc["complete"] is True
    assert sorted(doc["files"]) == sorted(R.shard_files((1, 3)))
    assert set(doc["sha256"]) == set(doc["files"])


def test_one_of_two_shards_is_marked_incomplete_everywhere(root, tmp_path):
    out = tmp_path / "half"
    _run(root, out, (0, 2))
    state = R.audit_completeness(out)
    assert (state.shards, state.done, state.missing) == (2, (0,), ("shard 1 of 2: never run",))
    build_database(out)
    info = _info(out)
    assert info["complete"] == "false" and "1 of 2 shards done" in info["incomplete"]
    assert "shard 1 of 2: never run" in incomplete_notice(out)

    r = CliRunner().invoke(cli, ["audit", "--rebuild-db", "--out", str(out)])
    assert r.exit_code == 0 and "INCOMPLETE audit: 1 of 2 shards done" in r.output
    r = CliRunner().invoke(cli, ["query", str(out), "SELECT count(*) AS n FROM image_scores"])
    assert r.exit_code == 0 and "note: INCOMPLETE audit" in r.output
    r = CliRunner().invoke(cli, ["report", str(out), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    page = (tmp_path / "rep" / "index.html").read_text(encoding="utf-8")
    head = page[:page.index("<main>") + 400]
    assert "INCOMPLETE audit: 1 of 2 shards done" in head

    # the other shard completes it: no notice anywhere
    _run(root, out, (1, 2))
    build_database(out)
    assert _info(out)["complete"] == "true" and incomplete_notice(out) is None
    r = CliRunner().invoke(cli, ["query", str(out), "SELECT count(*) AS n FROM image_scores"])
    assert r.exit_code == 0 and "INCOMPLETE" not in r.output


def test_a_shard_stopped_between_its_writes_is_incomplete(root, tmp_path, monkeypatch):
    out = tmp_path / "stopped"
    real = R.write_parquet
    calls = []

    def dying(path, *a, **kw):
        calls.append(Path(path))
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(path, *a, **kw)

    monkeypatch.setattr(R, "write_parquet", dying)
    with pytest.raises(OSError):
        _run(root, out, (0, 1))
    monkeypatch.setattr(R, "write_parquet", real)
    state = R.audit_completeness(out)
    assert not state.complete and "its last run did not finish" in state.missing[0]
    with pytest.raises(ManifestError, match=r"no parts of .*did not finish"):
        build_database(out)  # tables missing: refused, not half-built
    assert not (out / "audit.duckdb").exists()
    # the third table exists and the rest too, but the marker was never committed
    A.run_audit(config(root, out=out, force=True), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)
    assert R.audit_completeness(out).complete
    doc = read_marker(out, "audit-part-0-of-1")
    doc["complete"] = False
    (out / ".bddoia-audit-part-0-of-1.json").write_text(json.dumps(doc))
    build_database(out)
    assert _info(out)["complete"] == "false"
    assert "its last run did not finish" in _info(out)["incomplete"]


def test_a_part_removed_afterwards_is_incomplete(root, tmp_path):
    out = tmp_path / "removed"
    _run(root, out, (0, 1))
    assert R.audit_completeness(out).complete
    (out / "image_scores" / "part-0-of-1.parquet").unlink()
    state = R.audit_completeness(out)
    assert state.missing == ("shard 0 of 1: image_scores/part-0-of-1.parquet missing",)


def test_force_to_another_layout_drops_the_old_markers(root, tmp_path):
    out = tmp_path / "relayout"
    _run(root, out, (0, 2))
    A.run_audit(config(root, out=out, force=True), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)
    assert not (out / ".bddoia-audit-part-0-of-2.json").exists()
    assert R.audit_completeness(out).complete


def test_a_folder_without_markers_is_read_as_it_is(root, tmp_path):
    out = tmp_path / "unmarked"
    _run(root, out, (0, 1))
    (out / ".bddoia-audit-part-0-of-1.json").unlink()
    state = R.audit_completeness(out)
    assert state.complete and state.unmarked
    build_database(out)
    assert _info(out)["complete"] == "true"


def test_stale_temps_of_the_db_build_and_the_shards_are_swept(root, tmp_path):
    out = tmp_path / "temps"
    _run(root, out, (0, 1))
    dead = 2**22 + 12345  # above any pid_max default: no such process
    stale = [out / f".audit.duckdb.{dead}.h{host_tag()}.abc123.bddoia-tmp",
             out / f".audit.duckdb.{dead}.h{host_tag()}.abc123.bddoia-tmp.wal",
             out / "label_scores" / f".part-0-of-1.parquet.{dead}.h{host_tag()}.x1.bddoia-tmp"]
    for p in stale:
        p.write_bytes(b"x" * 10)
    build_database(out)
    assert not stale[0].exists() and not stale[1].exists()
    A.run_audit(config(root, out=out, force=True), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)
    assert not stale[2].exists()
    assert json.loads((out / "config" / "part-0-of-1.json").read_text())["rows"]
