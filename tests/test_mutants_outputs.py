"""Owned output folders and completion markers, held to exact results and messages.

Markers are written and read back here, the folders built file by file in ``tmp_path``; each
test asserts the whole marker, the exact set of files or the exact message, so a changed
condition, constant or message is seen (docs/MUTATION.md).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from bddoia_tools import outputs as O
from bddoia_tools.errors import ManifestError, OutputExistsError
from bddoia_tools.outputs import (
    add_owned,
    begin_outputs,
    check_out,
    checked_owned,
    claim_files,
    commit_outputs,
    file_sha256,
    foreign_entries,
    incomplete_reasons,
    install_tree,
    marker_path,
    owned_files,
    read_marker,
    remove_owned,
    require_complete,
    unfinished_writer,
    write_marker,
)
from bddoia_tools.safe_paths import UnsafePathError


def files(root: Path) -> dict[str, str]:
    """Every file under ``root`` (relative POSIX path -> text), markers included."""
    return {p.relative_to(root).as_posix(): p.read_text() for p in sorted(root.rglob("*"))
            if p.is_file()}


def put(root: Path, spec: dict[str, str]) -> Path:
    for rel, text in spec.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def marker(folder: Path, command: str) -> dict:
    return json.loads(marker_path(folder, command).read_text(encoding="utf-8"))


# ----------------------------------------------------------------------------- markers


def test_marker_path_and_write_marker_exact(tmp_path):
    assert marker_path(str(tmp_path), "report") == tmp_path / ".bddoia-report.json"
    put(tmp_path, {"a.txt": "abc", "s/b.txt": "hello"})
    p = write_marker(tmp_path, "report", ["s/b.txt", "a.txt", "a.txt", "gone.txt"],
                     extra={"k": 1})
    assert p == tmp_path / ".bddoia-report.json"
    assert marker(tmp_path, "report") == {
        "format": 1, "command": "report", "complete": True, "k": 1,
        "files": {"a.txt": 3, "gone.txt": None, "s/b.txt": 5}}
    assert list(marker(tmp_path, "report")["files"]) == ["a.txt", "gone.txt", "s/b.txt"]
    write_marker(tmp_path, "report", [], complete=0)
    assert marker(tmp_path, "report") == {"format": 1, "command": "report", "complete": False,
                                          "files": {}}
    assert not list(tmp_path.glob(".*tmp*"))


def test_read_marker_rejects_what_is_not_a_marker(tmp_path):
    m = marker_path(tmp_path, "x")
    assert read_marker(tmp_path, "x") is None
    for text in ("not json", "[]", '{"files": []}', '{"files": null}', '{"complete": true}',
                 b"\xff\xfe".decode("latin-1")):
        m.write_text(text, encoding="utf-8")
        assert read_marker(tmp_path, "x") is None, text
        assert owned_files(tmp_path, "x") == set() and checked_owned(tmp_path, "x") == set()
    m.write_bytes(b'{"files": {"\xff": 1}}')
    assert read_marker(tmp_path, "x") is None
    m.write_text('{"files": {"a": 1}, "extra": 2}')
    assert read_marker(tmp_path, "x") == {"files": {"a": 1}, "extra": 2}


def test_owned_and_checked_owned(tmp_path):
    (tmp_path / "out").mkdir()
    m = marker_path(tmp_path, "c")
    m.write_text(json.dumps({"files": {"a": 1, "d/b": 2, "/abs": 3, "../up": 4, "x\\..\\y": 5}}))
    assert owned_files(tmp_path, "c") == {"a", "d/b"}
    with pytest.raises(UnsafePathError) as e:
        checked_owned(tmp_path, "c")
    assert str(e.value) == (
        f"{m}: entry '../up' has a '..' component; it is never followed — a marker records what "
        "bddoia wrote and is never followed: remove that entry (or the marker) and re-run")
    (tmp_path / "link").symlink_to(tmp_path / "out" / "..", target_is_directory=True)
    m.write_text(json.dumps({"files": {"a": 1, "d/b": 2}}))
    assert checked_owned(tmp_path, "c") == {"a", "d/b"}
    m.write_text(json.dumps({"files": {"a": 1, "zz/../q": 2}}))
    with pytest.raises(UnsafePathError):
        checked_owned(tmp_path, "c")


# ----------------------------------------------------------------------------- foreign entries


def test_foreign_entries_exact(tmp_path):
    assert foreign_entries(tmp_path / "none") == []
    (tmp_path / "f").write_text("x")
    assert foreign_entries(tmp_path / "f") == []
    d = put(tmp_path / "d", {
        "mine.txt": "1", "sub/x.txt": "2", "user.txt": "3", "z_notes/n.txt": "4",
        ".bddoia.lock": "", ".bddoia-x.json.tmp": "", ".a.1.h0.r.bddoia-tmp.wal": "",
        "b.tmp": "", ".hidden": "", "splits/.bddoia-splits.json": '{"files": {}}',
        "plain/y.txt": "5"})
    (d / "linked").symlink_to(d / "splits", target_is_directory=True)
    put(d, {"deep/er/f.txt": "6"})
    write_marker(d, "clean", ["mine.txt", "sub/x.txt", "deep/er/f.txt"])
    (d / ".bddoia-broken.json").write_text("[]")
    assert foreign_entries(d) == [".hidden", "b.tmp", "linked", "plain", "user.txt", "z_notes"]


def test_foreign_entries_go_on_after_a_folder_with_a_marker(tmp_path):
    d = tmp_path / "d"
    put(d, {"a_sub/.bddoia-splits.json": '{"files": {}}'})
    put(d, {f"f{i}.txt": "x" for i in range(10)})
    put(d, {"z_sub/.bddoia-splits.json": '{"files": {}}'})
    assert foreign_entries(d) == [f"f{i}.txt" for i in range(10)]
    assert O._is_temp(".x.tmp") and O._is_temp(".x.bddoia-tmp.wal")
    assert not O._is_temp("x.tmp") and not O._is_temp(".x.tmpl")


# ----------------------------------------------------------------------------- check_out


def test_check_out_inputs(tmp_path):
    out = tmp_path / "out"
    (out / "in").mkdir(parents=True)
    (out / "in" / "f.json").write_text("{}")
    for inp, what in ((out, "is"), (out / "in", "contains"), (out / "in" / "f.json", "contains"),
                      (f"{out}/in/../in", "contains")):
        with pytest.raises(OutputExistsError) as e:
            check_out(out, command="report", inputs=[None, inp], force=True)
        assert str(e.value) == (f"{out} {what} an input of `bddoia report` ({inp}); writing "
                                "there could overwrite or delete it — choose another --out")
    assert check_out(out / "in", command="c", inputs=[out, tmp_path / "outx"], force=True) == \
        out / "in"
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputExistsError) as e:
        check_out(f, command="c")
    assert str(e.value) == f"{f} exists and is not a folder; choose another --out"
    assert check_out(str(tmp_path / "new"), command="c") == tmp_path / "new"


def test_check_out_foreign_files(tmp_path):
    out = put(tmp_path / "out", {f"u{i}.txt": "x" for i in range(6)})
    with pytest.raises(OutputExistsError) as e:
        check_out(out, command="c")
    assert str(e.value) == (f"{out} holds files that bddoia did not write (u0.txt, u1.txt, "
                            "u2.txt, u3.txt, u4.txt …); choose an empty or new --out, or pass "
                            "--force to write beside them (they are never deleted)")
    (out / "u5.txt").unlink()
    with pytest.raises(OutputExistsError) as e:
        check_out(out, command="c", elsewhere="pick another")
    assert str(e.value) == (f"{out} holds files that bddoia did not write (u0.txt, u1.txt, "
                            "u2.txt, u3.txt, u4.txt); pick another, or pass --force to write "
                            "beside them (they are never deleted)")
    assert check_out(out, command="c", force=True) == out
    assert check_out(out, command="c", own=["u0.txt", "u1.txt", "u2.txt", "u3.txt",
                                            "u4.txt"]) == out
    # another command's files: not foreign unless allow_bddoia is off
    other = put(tmp_path / "o", {"a.txt": "1", "b.txt": "2"})
    write_marker(other, "clean", ["a.txt"])
    write_marker(other, "audit", ["b.txt"])
    (other / ".bddoia.lock").write_text("")
    assert check_out(other, command="audit") == other
    with pytest.raises(OutputExistsError) as e:
        check_out(other, command="audit", allow_bddoia=False)
    assert "did not write (a.txt);" in str(e.value)  # markers and locks are not foreign


def test_check_out_own_folder_symlinked_out(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (out / "shards").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(UnsafePathError) as e:
        check_out(out, command="audit", own=["shards"], force=True)
    assert str(e.value) == (f"`bddoia audit` output {out}: entry 'shards/x' resolves outside "
                            f"{out} (to {tmp_path / 'elsewhere' / 'x'}); it is never followed — "
                            "replace shards by a real folder")
    (out / "inner").mkdir()
    (out / "tables").symlink_to(out / "inner", target_is_directory=True)
    assert check_out(out, command="audit", own=["tables"], force=True) == out


# ----------------------------------------------------------------------------- claim / add


def test_claim_files(tmp_path):
    out = put(tmp_path / "out", {"a.txt": "1", "b.txt": "2"})
    write_marker(out, "c", ["a.txt"])
    claim_files(out, "c", [out / "new.txt"])
    claim_files(out, "c", [out / "a.txt", out / "new.txt"], force=True)
    with pytest.raises(OutputExistsError) as e:
        claim_files(out, "c", [out / "a.txt"])
    assert str(e.value) == (f"{out / 'a.txt'} exists; pass --force to overwrite it or choose "
                            "another --out")
    for force in (False, True):
        with pytest.raises(OutputExistsError) as e:
            claim_files(out, "c", [str(out / "b.txt")], force=force)
        assert str(e.value) == (f"{out / 'b.txt'} exists and was not written by `bddoia c`; "
                                "move it away or choose another --out (--force replaces only "
                                "files bddoia wrote)")
    claim_files(tmp_path / "none", "c", [tmp_path / "none" / "x"])
    with pytest.raises(OutputExistsError, match="was not written by"):
        claim_files(out, "c", [out / "missing.txt", out / "b.txt"], force=True)


def test_rel(tmp_path, monkeypatch):
    assert O._rel(tmp_path, tmp_path / "a" / "b") == "a/b"
    monkeypatch.chdir(tmp_path)
    assert O._rel(tmp_path / "out", "out/x/c") == "x/c"  # a relative path, resolved
    assert O._rel(Path("out"), tmp_path / "out" / "d") == "d"
    out = put(tmp_path / "out", {"a.txt": "1"})
    write_marker(out, "c", ["a.txt"])
    claim_files(out, "c", [Path("out/a.txt")], force=True)
    with pytest.raises(OutputExistsError, match="pass --force"):
        claim_files(Path("out"), "c", [out / "a.txt"])


def test_add_owned_keeps_what_exists(tmp_path):
    out = put(tmp_path / "out", {"a": "1", "b": "22", "c": "333"})
    write_marker(out, "c", ["a", "gone"])
    add_owned(out, "c", [out / "b"])
    assert marker(out, "c")["files"] == {"a": 1, "b": 2}
    assert add_owned(out, "c", [str(out / "c")]) == marker_path(out, "c")
    assert marker(out, "c")["files"] == {"a": 1, "b": 2, "c": 3}


# ----------------------------------------------------------------------------- install / remove


def test_install_tree_exact(tmp_path):
    out = put(tmp_path / "out", {"keep.txt": "user", "old/x.txt": "x", "old2/deep/y.txt": "y",
                                 "same.txt": "old"})
    write_marker(out, "r", ["old/x.txt", "old2/deep/y.txt", "same.txt"])
    built = put(tmp_path / "built", {"same.txt": "new", "n/a.txt": "A", "n/m/b.txt": "B"})
    (built / "ln").symlink_to("same.txt")
    with pytest.raises(OutputExistsError) as e:
        install_tree(built, out, "r")
    assert str(e.value) == (f"{out} holds an earlier `bddoia r` output; pass --force to "
                            "replace it or choose another --out")
    new = install_tree(built, out, "r", force=True)
    assert new == ["ln", "n/a.txt", "n/m/b.txt", "same.txt"]
    assert not built.exists()
    got = files(out)
    m = json.loads(got.pop(".bddoia-r.json"))
    assert m == {"format": 1, "command": "r", "complete": True,
                 "files": {"ln": 3, "n/a.txt": 1, "n/m/b.txt": 1, "same.txt": 3}}
    assert got == {"keep.txt": "user", "ln": "new", "n/a.txt": "A", "n/m/b.txt": "B",
                   "same.txt": "new"}
    assert (out / "ln").is_symlink()
    assert sorted(p.name for p in out.iterdir()) == [".bddoia-r.json", "keep.txt", "ln", "n",
                                                     "same.txt"]


def test_install_tree_clash_ellipsis_after_five(tmp_path):
    for n, tail in ((5, "c0, c1, c2, c3, c4 would"), (6, "c0, c1, c2, c3, c4 … would")):
        out = put(tmp_path / f"out{n}", {f"c{i}": "user" for i in range(n)})
        built = put(tmp_path / f"b{n}", {f"c{i}": "new" for i in range(n)})
        with pytest.raises(OutputExistsError) as e:
            install_tree(built, out, "r")
        assert str(e.value).startswith(f"{out}: {tail} be overwritten"), str(e.value)


def test_install_tree_keeps_a_staging_folder_it_cannot_empty(tmp_path):
    built = put(tmp_path / "b", {"f": "1"})
    (built / "empty").mkdir()  # no file: not installed, so the staging folder stays
    assert install_tree(built, tmp_path / "out", "r") == ["f"]
    assert sorted(p.name for p in built.iterdir()) == ["empty"]


def test_install_tree_into_a_new_nested_folder(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    assert install_tree(put(tmp_path / "b", {"f": "1"}), out, "r") == ["f"]
    assert files(out)["f"] == "1"


def test_install_tree_messages_name_the_output(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (out / "figs").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    built = put(tmp_path / "b", {"figs/f.png": "1"})
    with pytest.raises(UnsafePathError) as e:
        install_tree(built, out, "report")
    assert str(e.value) == (f"`bddoia report` output {out}: entry 'figs/f.png' resolves outside "
                            f"{out} (to {tmp_path / 'elsewhere' / 'f.png'}); it is never "
                            "followed — replace that symlinked folder by a real one")
    (out / "figs").unlink()
    real_mkdir = Path.mkdir

    def swap(self, *a, **kw):  # the folder turns out a symlink leading out once made
        if self == out / "figs":
            self.symlink_to(tmp_path / "elsewhere", target_is_directory=True)
            return None
        return real_mkdir(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", swap)
    with pytest.raises(UnsafePathError) as e:
        install_tree(built, out, "report")
    assert str(e.value) == (f"`bddoia report` output {out}: entry 'figs/f.png' resolves outside "
                            f"{out} (to {tmp_path / 'elsewhere' / 'f.png'}); it is never "
                            "followed")
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_install_tree_refuses_a_clash_listing_five(tmp_path):
    out = put(tmp_path / "out", {f"c{i}": "user" for i in range(7)})
    built = put(tmp_path / "b", {f"c{i}": "new" for i in range(7)})
    with pytest.raises(OutputExistsError) as e:
        install_tree(built, out, "r")
    assert str(e.value) == (f"{out}: c0, c1, c2, c3, c4 … would be overwritten but was not "
                            "written by `bddoia r`; move it away or choose another --out")
    built2 = put(tmp_path / "b2", {"c0": "new", "fresh": "f"})
    with pytest.raises(OutputExistsError) as e:
        install_tree(built2, out, "r")
    assert str(e.value).startswith(f"{out}: c0 would be overwritten")
    assert files(out) == {f"c{i}": "user" for i in range(7)}
    install_tree(put(tmp_path / "b3", {"fresh": "f"}), tmp_path / "made", "r")
    assert files(tmp_path / "made")["fresh"] == "f"


def test_install_tree_marks_incomplete_while_moving(tmp_path, monkeypatch):
    out = put(tmp_path / "out", {"old.txt": "o"})
    write_marker(out, "r", ["old.txt"])
    built = put(tmp_path / "b", {"a.txt": "1", "b.txt": "2"})
    seen = []
    real = O.replace_file

    def spy(src, folder, entry, **kw):
        seen.append((entry, marker(out, "r")))
        return real(src, folder, entry, **kw)

    monkeypatch.setattr(O, "replace_file", spy)
    install_tree(built, out, "r", force=True)
    during = {"format": 1, "command": "r", "complete": False,
              "files": {"a.txt": None, "b.txt": None, "old.txt": 1}}
    assert seen[0] == ("a.txt", during)
    assert seen[1][0] == "b.txt" and seen[1][1]["complete"] is False


def test_remove_owned(tmp_path):
    d = put(tmp_path / "d", {"a": "1", "s/t/b": "2", "s/u": "3", "user": "4", "z": "5",
                             "m/n": "6", "c/d/e": "7"})
    write_marker(d, "r", ["z", "a", "s/t/b", "m/n", "c/d/e"])
    assert remove_owned(d, "r") == ["c/d/e", "s/t/b", "m/n", "a", "z"]  # deepest, then by name
    assert files(d) == {"s/u": "3", "user": "4"}
    assert not (d / "s" / "t").exists() and not (d / "c").exists() and not (d / "m").exists()
    assert remove_owned(d, "r") == []


# ----------------------------------------------------------------------------- completion


def test_file_sha256_reads_in_chunks(tmp_path):
    p = tmp_path / "big"
    data = bytes(range(256)) * 8193  # > 2 MiB, not a multiple of the chunk
    p.write_bytes(data)
    assert file_sha256(p) == hashlib.sha256(data).hexdigest()
    assert file_sha256(str(p)) == hashlib.sha256(data).hexdigest()


def test_begin_and_commit_outputs(tmp_path):
    d = put(tmp_path / "d", {"a": "1", "b": "22"})
    write_marker(d, "clean", ["old"])
    begin_outputs(d, "clean", ["a", "b"])
    assert marker(d, "clean") == {"format": 1, "command": "clean", "complete": False,
                                  "files": {"a": 1, "b": 2, "old": None}}
    assert begin_outputs(tmp_path / "new", "clean", ["x"]) == marker_path(tmp_path / "new", "clean")
    commit_outputs(d, "clean", ["b", "a", "b"])
    sha = {k: hashlib.sha256(v.encode()).hexdigest() for k, v in (("a", "1"), ("b", "22"))}
    assert marker(d, "clean") == {"format": 1, "command": "clean", "complete": True,
                                  "files": {"a": 1, "b": 2}, "sha256": sha}


def test_incomplete_reasons_exact(tmp_path):
    d = put(tmp_path / "d", {"a": "1", "b": "22", "c": "3"})
    assert incomplete_reasons(d, "clean") == []
    commit_outputs(d, "clean", ["a", "b", "c"])
    assert incomplete_reasons(d, "clean", verify=["a"]) == []
    (d / "a").write_text("9")  # same size, other bytes
    assert incomplete_reasons(d, "clean") == []
    assert incomplete_reasons(d, "clean", verify=["a"]) == ["a changed since it was written"]
    (d / "b").write_text("333")
    (d / "c").unlink()
    assert incomplete_reasons(d, "clean", verify=["a", "b"]) == [
        "c missing", "a, b changed since it was written"]
    # an ownership-only marker (no checksums) reads complete whatever the files
    write_marker(d, "report", ["a", "gone"])
    assert incomplete_reasons(d, "report") == []
    # an unfinished run: missing files and the marker's state, no size check
    write_marker(d, "splits", ["a", "b", "gone1", "gone2"], complete=False)
    (d / "b").write_text("4444")
    assert incomplete_reasons(d, "splits") == ["its last run did not finish",
                                               "gone1, gone2 missing"]
    m = marker_path(d, "x")
    m.write_text(json.dumps({"complete": True, "sha256": [], "files": {"a": 99}}))
    assert incomplete_reasons(d, "x") == []
    m.write_text(json.dumps({"complete": True, "sha256": {}, "files": {"a": 99, "d": 1}}))
    assert incomplete_reasons(d, "x") == ["d missing", "a changed since it was written"]
    (tmp_path / "outside").write_text("o")
    (d / "ln").symlink_to(tmp_path / "outside")
    m.write_text(json.dumps({"complete": True, "sha256": {}, "files": {
        "a": 1, "../up": 1, "ln": 1, "sub": 1}}))
    (d / "sub").mkdir()
    assert incomplete_reasons(d, "x") == [
        "sub missing", "its marker lists '../up', 'ln' outside the folder"]


def test_require_complete(tmp_path):
    d = put(tmp_path / "d", {"a": "1", "b": "2"})
    require_complete(d / "a")
    require_complete(tmp_path / "nofolder" / "a")
    commit_outputs(d, "clean", ["a"])
    require_complete(d / "a")
    require_complete(d / "b")  # not listed
    (d / "a").write_text("9")
    require_complete(d / "a", verify=False)
    with pytest.raises(ManifestError) as e:
        require_complete(str(d / "a"))
    assert str(e.value) == (f"{d} is incomplete (a changed since it was written); re-run "
                            "`bddoia clean` with --force to write it again")
    (d / "a").write_text("1")
    write_marker(d, "apply", ["b", "gone"], complete=False)
    marker_path(d, "broken").write_text("[]")
    with pytest.raises(ManifestError) as e:
        require_complete(d / "b")
    assert str(e.value) == (f"{d} is incomplete (its last run did not finish; gone missing); "
                            "re-run `bddoia apply` with --force to write it again")


def test_require_complete_reads_only_the_markers_listing_the_file(tmp_path):
    d = put(tmp_path / "d", {"a": "1", "b": "2"})
    marker_path(d, "aaa").write_text("[]")  # unreadable: skipped
    write_marker(d, "abc", ["b", "gone"], complete=False)  # lists another file: skipped
    commit_outputs(d, "clean", ["a"])
    require_complete(d / "a")
    (d / "a").write_text("9")
    with pytest.raises(ManifestError, match="a changed since it was written"):
        require_complete(d / "a")


def test_unfinished_writer(tmp_path):
    d = put(tmp_path / "d", {"a": "1", "b": "2"})
    assert unfinished_writer(d / "a") is None
    assert unfinished_writer(tmp_path / "none" / "a") is None
    write_marker(d, "clean", ["a"])
    marker_path(d, "bad").write_text("{")
    assert unfinished_writer(d / "a") is None
    write_marker(d, "splits", ["a"], complete=False)
    write_marker(d, "zeta", ["a"], complete=False)
    assert unfinished_writer(str(d / "a")) == "splits"
    assert unfinished_writer(d / "b") is None
    marker_path(d, "odd").write_text(json.dumps({"files": {"b": 1}}))  # no "complete" key
    assert unfinished_writer(d / "b") is None
