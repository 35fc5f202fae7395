"""The path checks and the one place that deletes, replaces and links, held to exact results.

Folders and symlinks are built in ``tmp_path``; each test asserts the exact reason, message,
return value or the files left, so a changed condition, constant or message is seen
(docs/MUTATION.md).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from bddoia_tools import safe_paths as SP
from bddoia_tools.atomic import TEMP_SUFFIX
from bddoia_tools.safe_paths import (
    LINK_MODES,
    UnsafePathError,
    contained,
    entry_problem,
    link_file,
    outside_reason,
    remove_empty_dirs,
    remove_file,
    replace_file,
)


def tree(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() + ("/" if p.is_dir() and not p.is_symlink()
                                                    else "") for p in root.rglob("*"))


def test_entry_problem_exact():
    assert [entry_problem(e) for e in (3, None, b"a", ["a"])] == [
        "is int, not a relative path", "is NoneType, not a relative path",
        "is bytes, not a relative path", "is list, not a relative path"]
    assert entry_problem("a\0b") == "holds a NUL character"
    for e in ("/a", "\\a", "C:a", "c:\\a", "Z:/a", "a:b"):
        assert entry_problem(e) == "is an absolute path", e
    for e in ("..", "a/..", "a\\..\\b", "a/b/../../c"):
        assert entry_problem(e) == "has a '..' component", e
    for e in ("", ".", "./", "./."):
        assert entry_problem(e) == "names no file (it is empty or the folder itself)", e
    for e in ("a", "a/b", "./a", "a..b", "...", "1:a", "ab:c", "a b"):
        assert entry_problem(e) is None, e


def test_inside():
    assert SP._inside("/a/b", "/a/b")
    assert SP._inside("/a/b/c", "/a/b")
    assert not SP._inside("/a/bc", "/a/b")
    assert not SP._inside("/a", "/a/b")


def test_outside_reason_follow_and_not(tmp_path):
    base = tmp_path / "base"
    (base / "sub").mkdir(parents=True)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "f").write_text("x")
    (base / "out").symlink_to(tmp_path / "other", target_is_directory=True)
    (base / "lnk").symlink_to(tmp_path / "other" / "f")
    (base / "inl").symlink_to(base / "sub", target_is_directory=True)
    assert outside_reason(base, "../x") == "has a '..' component"
    assert outside_reason(base, "sub/f") is None
    assert outside_reason(base, "out/f") == (
        f"resolves outside {base} (to {tmp_path / 'other' / 'f'})")
    assert outside_reason(base, "out\\f") == (
        f"resolves outside {base} (to {tmp_path / 'other' / 'f'})")
    assert outside_reason(base, "out/f", follow=True) == (
        f"resolves outside {base} (to {tmp_path / 'other' / 'f'})")
    # the last component: a symlink there is acted on itself unless followed
    assert outside_reason(base, "lnk") is None
    assert outside_reason(base, "lnk", follow=True) == (
        f"resolves outside {base} (to {tmp_path / 'other' / 'f'})")
    assert outside_reason(base, "out") is None
    assert outside_reason(base, "out", follow=True) == (
        f"resolves outside {base} (to {tmp_path / 'other'})")
    assert outside_reason(base, "inl/f", follow=True) is None
    assert outside_reason(str(base), "inl/f") is None
    # a folder given through a symlink: the check is on the resolved folder
    (tmp_path / "via").symlink_to(base, target_is_directory=True)
    assert outside_reason(tmp_path / "via", "sub/f") is None
    assert outside_reason(tmp_path / "via", "out/f") == (
        f"resolves outside {tmp_path / 'via'} (to {tmp_path / 'other' / 'f'})")


def test_contained_message_and_path(tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "o").symlink_to(tmp_path / "o", target_is_directory=True)
    assert contained(tmp_path / "b", "s\\x", source="m") == tmp_path / "b" / "s" / "x"
    assert contained(str(tmp_path / "b"), "x", source="m") == tmp_path / "b" / "x"
    with pytest.raises(UnsafePathError) as e:
        contained(tmp_path / "b", "o/x", source="src.json: row 3")
    assert str(e.value) == (f"src.json: row 3: entry 'o/x' resolves outside {tmp_path / 'b'} "
                            f"(to {tmp_path / 'o' / 'x'}); it is never followed")
    with pytest.raises(UnsafePathError) as e:
        contained(tmp_path / "b", "/x", source=Path("m.json"), hint="remove it")
    assert str(e.value) == "m.json: entry '/x' is an absolute path; it is never followed — remove it"
    (tmp_path / "b" / "f").symlink_to(tmp_path / "o")
    assert contained(tmp_path / "b", "f", source="m") == tmp_path / "b" / "f"
    with pytest.raises(UnsafePathError, match="resolves outside"):
        contained(tmp_path / "b", "f", source="m", follow=True)


def test_remove_file(tmp_path):
    d = tmp_path / "d"
    (d / "sub").mkdir(parents=True)
    (d / "f").write_text("x")
    (tmp_path / "t").write_text("target")
    (d / "ln").symlink_to(tmp_path / "t")
    assert remove_file(d, "f", source="m") is True
    assert remove_file(d, "f", source="m") is False
    assert remove_file(d, "sub", source="m") is False
    assert remove_file(d, "ln", source="m") is True
    assert (tmp_path / "t").read_text() == "target"
    assert tree(d) == ["sub/"]
    with pytest.raises(UnsafePathError) as e:
        remove_file(d, "../t", source="m", hint="h")
    assert str(e.value) == "m: entry '../t' has a '..' component; it is never followed — h"
    assert (tmp_path / "t").exists()


def test_remove_file_permission(tmp_path, monkeypatch):
    d = tmp_path / "d"
    (d / "sub").mkdir(parents=True)
    (d / "f").write_text("x")

    def denied(self, missing_ok=False):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "unlink", denied)
    with pytest.raises(PermissionError):
        remove_file(d, "f", source="m")
    assert remove_file(d, "sub", source="m") is False  # a folder (macOS says EPERM for one)


def test_remove_empty_dirs(tmp_path):
    d = tmp_path / "d"
    for rel in ("a/b/c", "a/keep", "e/f", "g", "w\\x"):
        (d / rel.replace("\\", "/")).mkdir(parents=True)
    (d / "a" / "keep" / "file").write_text("x")
    (tmp_path / "o" / "p").mkdir(parents=True)
    (d / "ln").symlink_to(tmp_path / "o", target_is_directory=True)
    remove_empty_dirs(d, ["a/b/c/x.txt", "a/keep/file", "e/f/y", "ln/p/z", "../o/p/q", "/abs/q",
                          3, "g", "w\\x\\y"])
    assert tree(d) == ["a/", "a/keep/", "a/keep/file", "g/", "ln"]
    assert (tmp_path / "o" / "p").is_dir()
    remove_empty_dirs(str(d), ["a/keep/file"])
    assert (d / "a" / "keep").is_dir()
    # a folder inside that resolves out of it (its parent a symlink) is left alone
    (tmp_path / "o" / "p" / "q").mkdir()
    remove_empty_dirs(d, ["ln/p/q/z"])
    assert (tmp_path / "o" / "p" / "q").is_dir() and (tmp_path / "o" / "p").is_dir()


def test_replace_file(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    src = tmp_path / "src"
    src.write_text("new")
    assert replace_file(src, d, "a\\b\\c.txt", source="m") == d / "a" / "b" / "c.txt"
    assert (d / "a" / "b" / "c.txt").read_text() == "new" and not src.exists()
    (tmp_path / "t").write_text("target")
    (d / "ln").symlink_to(tmp_path / "t")
    src.write_text("over")
    replace_file(str(src), str(d), "ln", source="m")
    assert not (d / "ln").is_symlink() and (d / "ln").read_text() == "over"
    assert (tmp_path / "t").read_text() == "target"
    (tmp_path / "o").mkdir()
    (d / "out").symlink_to(tmp_path / "o", target_is_directory=True)
    src.write_text("x")
    with pytest.raises(UnsafePathError) as e:
        replace_file(src, d, "out/f", source="m", hint="h")
    assert str(e.value) == (f"m: entry 'out/f' resolves outside {d} (to {tmp_path / 'o' / 'f'});"
                            " it is never followed — h")
    assert src.exists() and list((tmp_path / "o").iterdir()) == []


def test_replace_file_checks_the_folders_it_made(tmp_path, monkeypatch):
    d = tmp_path / "d"
    d.mkdir()
    (tmp_path / "o").mkdir()
    src = tmp_path / "src"
    src.write_text("x")
    real_mkdir = Path.mkdir

    def swap(self, *a, **kw):  # the folder appears as a symlink leading out once made
        if self == d / "s":
            self.symlink_to(tmp_path / "o", target_is_directory=True)
            return None
        return real_mkdir(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", swap)
    with pytest.raises(UnsafePathError) as e:
        replace_file(src, d, "s/f", source="m", hint="h")
    assert str(e.value) == (f"m: entry 's/f' resolves outside {d} (to {tmp_path / 'o' / 'f'}); "
                            "it is never followed — h")
    assert list((tmp_path / "o").iterdir()) == [] and src.exists()


def test_no_hint_means_no_dash(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (tmp_path / "src").write_text("x")
    msg = "m: entry '../x' has a '..' component; it is never followed"
    for call in (lambda: remove_file(d, "../x", source="m"),
                 lambda: replace_file(tmp_path / "src", d, "../x", source="m"),
                 lambda: link_file(tmp_path, "src", d, "../x", mode="copy", source="m"),
                 lambda: contained(d, "../x", source="m")):
        with pytest.raises(UnsafePathError) as e:
            call()
        assert str(e.value) == msg


def test_link_file_destination_messages_carry_the_hint(tmp_path, monkeypatch):
    s, out = _src(tmp_path), tmp_path / "out"
    with pytest.raises(UnsafePathError) as e:
        link_file(s, "sub/a.jpg", out, "../a.jpg", mode="copy", source="r", hint="h")
    assert str(e.value) == "r: entry '../a.jpg' has a '..' component; it is never followed — h"
    (tmp_path / "o").mkdir()
    real_mkdir = Path.mkdir

    def swap(self, *a, **kw):  # the folder turns out a symlink leading out once made
        if self == out / "d":
            self.symlink_to(tmp_path / "o", target_is_directory=True)
            return None
        return real_mkdir(self, *a, **kw)

    out.mkdir()
    monkeypatch.setattr(Path, "mkdir", swap)
    with pytest.raises(UnsafePathError) as e:
        link_file(s, "sub/a.jpg", out, "d/a.jpg", mode="copy", source="r", hint="h")
    assert str(e.value) == (f"r: entry 'd/a.jpg' resolves outside {out} (to "
                            f"{tmp_path / 'o' / 'a.jpg'}); it is never followed — h")
    assert list((tmp_path / "o").iterdir()) == []


def _src(tmp_path: Path) -> Path:
    s = tmp_path / "src"
    (s / "sub").mkdir(parents=True)
    (s / "sub" / "a.jpg").write_bytes(b"pixels")
    os.utime(s / "sub" / "a.jpg", (1_000_000, 1_000_000))
    return s


def test_link_file_modes(tmp_path):
    s, out = _src(tmp_path), tmp_path / "out"
    assert LINK_MODES == ("hardlink", "copy")
    assert link_file(s, "sub\\a.jpg", out, "data\\x\\a.jpg", mode="hardlink", source="r") == \
        "hardlink"
    dst = out / "data" / "x" / "a.jpg"
    assert os.stat(dst).st_ino == os.stat(s / "sub" / "a.jpg").st_ino
    assert link_file(str(s), "sub/a.jpg", str(out), "c.jpg", mode="copy", source="r") == "copy"
    assert (out / "c.jpg").read_bytes() == b"pixels"
    assert os.stat(out / "c.jpg").st_ino != os.stat(s / "sub" / "a.jpg").st_ino
    assert os.stat(out / "c.jpg").st_mtime == 1_000_000  # copystat
    # over an existing file, and over a symlink (replaced, never followed)
    (out / "c.jpg").write_bytes(b"old")
    (tmp_path / "victim").write_bytes(b"victim")
    (out / "v.jpg").symlink_to(tmp_path / "victim")
    link_file(s, "sub/a.jpg", out, "c.jpg", mode="copy", source="r")
    link_file(s, "sub/a.jpg", out, "v.jpg", mode="hardlink", source="r")
    assert (out / "c.jpg").read_bytes() == b"pixels" and not (out / "v.jpg").is_symlink()
    assert (tmp_path / "victim").read_bytes() == b"victim"
    # linking again onto the same file leaves no temp
    link_file(s, "sub/a.jpg", out, "v.jpg", mode="hardlink", source="r")
    assert [p.name for p in out.iterdir() if TEMP_SUFFIX in p.name] == []
    with pytest.raises(ValueError) as e:
        link_file(s, "sub/a.jpg", out, "d.jpg", mode="symlink", source="r")
    assert str(e.value) == "unknown link mode 'symlink'; one of ('hardlink', 'copy')"


def test_link_file_falls_back_to_a_copy(tmp_path, monkeypatch):
    s, out = _src(tmp_path), tmp_path / "out"

    def no_links(*a, **kw):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(os, "link", no_links)
    assert link_file(s, "sub/a.jpg", out, "a.jpg", mode="hardlink", source="r") == "copy"
    assert (out / "a.jpg").read_bytes() == b"pixels"
    assert os.stat(out / "a.jpg").st_mtime == 1_000_000


def test_link_file_follows_a_source_symlink_inside(tmp_path):
    s, out = _src(tmp_path), tmp_path / "out"
    (s / "ln.jpg").symlink_to(s / "sub" / "a.jpg")
    assert link_file(s, "ln.jpg", out, "a.jpg", mode="hardlink", source="r") == "hardlink"
    assert not (out / "a.jpg").is_symlink()
    assert os.stat(out / "a.jpg").st_ino == os.stat(s / "sub" / "a.jpg").st_ino
    assert link_file(s, "ln.jpg", out, "b.jpg", mode="copy", source="r") == "copy"
    assert not (out / "b.jpg").is_symlink() and (out / "b.jpg").read_bytes() == b"pixels"


def test_link_file_refusals(tmp_path):
    s, out = _src(tmp_path), tmp_path / "out"
    (tmp_path / "secret").write_bytes(b"s")
    (s / "esc.jpg").symlink_to(tmp_path / "secret")
    with pytest.raises(UnsafePathError) as e:
        link_file(s, "esc.jpg", out, "a.jpg", mode="copy", source="r", hint="h")
    assert str(e.value) == (f"r: entry 'esc.jpg' resolves outside {s} (to {tmp_path / 'secret'});"
                            " it is never followed — h")
    with pytest.raises(UnsafePathError) as e:
        link_file(s, "sub/a.jpg", out, "../a.jpg", mode="copy", source="r")
    assert str(e.value) == "r: entry '../a.jpg' has a '..' component; it is never followed"
    out.mkdir()
    (out / "data").symlink_to(s / "sub", target_is_directory=True)
    with pytest.raises(UnsafePathError) as e:
        link_file(s, "sub/a.jpg", out, "data/a.jpg", mode="copy", source="r")
    assert "resolves outside" in str(e.value)
    # a destination folder inside the source folder
    with pytest.raises(UnsafePathError) as e:
        link_file(tmp_path, "src/sub/a.jpg", tmp_path, "src/sub/b.jpg", mode="copy", source="r")
    assert str(e.value) == (f"r: {tmp_path / 'src' / 'sub' / 'b.jpg'} lies inside the source "
                            f"folder {tmp_path}; writing there would replace a source file — "
                            "choose another output folder")
    assert tree(s) == ["esc.jpg", "sub/", "sub/a.jpg"]
    # a sibling whose name starts like the source's is not inside it
    sib = tmp_path / "src2"
    assert link_file(s, "sub/a.jpg", sib, "a.jpg", mode="copy", source="r") == "copy"
