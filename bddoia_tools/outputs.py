"""Output folders a command owns: what it wrote, so ``--force`` replaces that and nothing else.

Every command that writes into a folder records the files it wrote in a marker
``<folder>/.bddoia-<command>.json`` (written last, atomically)::

    {"format": 1, "command": "report", "complete": true, "files": {"index.html": 5123, ...}}

``files`` maps each path (relative, POSIX) to its size in bytes. The marker is the only
authority on ownership: with ``--force`` a command deletes or overwrites files listed in *its
own* marker, never a file it did not write (a user's notes, another command's outputs, the
inputs). While a command replaces its outputs the marker says ``"complete": false`` and lists
the old and the new files, so an interrupted run is cleaned up by the next one.

Rules shared by every command (:func:`check_out`):

- ``--out`` must not be, or contain, one of the command's inputs (``report AUDIT --out AUDIT``
  is refused, with or without ``--force``);
- a folder holding files that no bddoia command wrote is refused without ``--force``; with
  ``--force`` the command writes beside them and leaves them alone;
- a file the command would write over but did not write itself is refused even with ``--force``;
- a marker is a record, never an instruction: an entry that is absolute, has ``..`` or resolves
  (symlinks included) outside the folder is refused (:class:`~bddoia_tools.safe_paths.
  UnsafePathError` naming the marker and the entry), and every delete and replace goes through
  :mod:`bddoia_tools.safe_paths`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

from bddoia_tools.atomic import write_json_atomic
from bddoia_tools.errors import ManifestError, OutputExistsError
from bddoia_tools.safe_paths import (
    contained,
    entry_problem,
    outside_reason,
    remove_empty_dirs,
    remove_file,
    replace_file,
)

MARKER_PREFIX = ".bddoia-"
MARKER_SUFFIX = ".json"
FORMAT = 1
#: Names a bddoia command keeps in an output folder besides its outputs (locks, temps, markers).
_OWN_HIDDEN = (MARKER_PREFIX, ".bddoia.lock")


def marker_path(folder: str | Path, command: str) -> Path:
    return Path(folder) / f"{MARKER_PREFIX}{command}{MARKER_SUFFIX}"


def read_marker(folder: str | Path, command: str) -> dict | None:
    """The marker ``command`` left in ``folder``, or None (absent or unreadable)."""
    p = marker_path(folder, command)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("files"), dict):
        return None
    return doc


def owned_files(folder: str | Path, command: str) -> set[str]:
    """Relative paths ``command`` recorded as its own in ``folder`` (empty without a marker).

    An entry that cannot name a file inside ``folder`` by its text (absolute, ``..``) is no
    one's: it is left out here and refused by :func:`checked_owned`."""
    doc = read_marker(folder, command)
    return {str(k) for k in doc["files"] if entry_problem(k) is None} if doc else set()


#: What to do about a marker entry outside its folder.
_MARKER_HINT = ("a marker records what bddoia wrote and is never followed: remove that entry "
                "(or the marker) and re-run")


def checked_owned(folder: str | Path, command: str) -> set[str]:
    """:func:`owned_files`, each entry checked to lie inside ``folder`` (symlinks included).

    Raises:
        UnsafePathError: an entry is absolute, has ``..`` or resolves outside ``folder``; the
            message names the marker and the entry.
    """
    doc = read_marker(folder, command)
    if doc is None:
        return set()
    for k in sorted(map(str, doc["files"])):
        contained(folder, k, source=marker_path(folder, command), hint=_MARKER_HINT)
    return {str(k) for k in doc["files"]}


def _all_owned(folder: Path) -> set[str]:
    """Top-level names in ``folder`` that some bddoia command wrote."""
    names: set[str] = set()
    for m in folder.glob(f"{MARKER_PREFIX}*{MARKER_SUFFIX}"):
        command = m.name[len(MARKER_PREFIX):-len(MARKER_SUFFIX)]
        names |= {f.split("/", 1)[0] for f in owned_files(folder, command)}
    return names


def foreign_entries(folder: str | Path) -> list[str]:
    """Top-level names in ``folder`` that no bddoia command wrote (sorted).

    A subfolder that holds a bddoia marker of its own (e.g. ``OUT/splits/``) counts as written.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    owned = _all_owned(folder)
    out = []
    for entry in folder.iterdir():
        name = entry.name
        if name in owned or name.startswith(_OWN_HIDDEN) or _is_temp(name):
            continue
        if entry.is_dir() and not entry.is_symlink() and any(
                entry.glob(f"{MARKER_PREFIX}*{MARKER_SUFFIX}")):
            continue
        out.append(name)
    return sorted(out)


def _is_temp(name: str) -> bool:
    """A temp file of an atomic write (``.<name>.<random>.tmp``)."""
    return name.startswith(".") and (name.endswith(".tmp") or ".bddoia-tmp" in name)


def _resolve(p: str | Path) -> Path:
    return Path(os.path.abspath(os.path.expanduser(str(p))))


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_out(out: str | Path, *, command: str, inputs: Iterable[str | Path | None] = (),
              force: bool = False, allow_bddoia: bool = True,
              elsewhere: str = "choose an empty or new --out",
              own: Iterable[str] = ()) -> Path:
    """Check that ``command`` may write into ``out``; raise :class:`OutputExistsError` if not.

    Args:
        out: the output folder (need not exist).
        command: the command's name (its marker is ``.bddoia-<command>.json``).
        inputs: files and folders the command reads; ``out`` may be neither one of them nor a
            folder that contains one.
        force: allow writing into a folder that holds files no bddoia command wrote (they are
            left alone) and replacing this command's own earlier outputs.
        allow_bddoia: files other bddoia commands wrote do not count as foreign (e.g. ``clean``'s
            folder later holds ``splits/``).
        elsewhere: the other way out of a folder of foreign files, for a command whose folder is
            not an ``--out`` (``splits`` writes ``OUT/splits``).
        own: top-level names the command writes that are never foreign, whatever the markers
            say yet (``audit``'s shards start at once: one may have made its table folders
            before writing its marker).

    Returns:
        ``out`` as a :class:`Path`.
    """
    out_p = Path(out)
    real = _resolve(out_p)
    for inp in inputs:
        if inp is None:
            continue
        ip = _resolve(inp)
        if _inside(ip, real):
            what = "is" if ip == real else "contains"
            raise OutputExistsError(
                f"{out_p} {what} an input of `bddoia {command}` ({inp}); writing there could "
                "overwrite or delete it — choose another --out")
    if out_p.exists() and not out_p.is_dir():
        raise OutputExistsError(f"{out_p} exists and is not a folder; choose another --out")
    if not out_p.is_dir():
        return out_p
    foreign = foreign_entries(out_p) if allow_bddoia else sorted(
        e.name for e in out_p.iterdir() if e.name not in owned_files(out_p, command)
        and not e.name.startswith(_OWN_HIDDEN))
    own = set(own)
    for name in sorted(own):  # a folder the command writes into, made a symlink leading out
        if (out_p / name).is_symlink():
            contained(out_p, f"{name}/x", source=f"`bddoia {command}` output {out_p}",
                      hint=f"replace {name} by a real folder")
    foreign = [e for e in foreign if e not in own]
    if foreign and not force:
        shown = ", ".join(foreign[:5]) + (" …" if len(foreign) > 5 else "")
        raise OutputExistsError(
            f"{out_p} holds files that bddoia did not write ({shown}); {elsewhere}, or pass "
            "--force to write beside them (they are never deleted)")
    return out_p


def write_marker(folder: str | Path, command: str, files: Iterable[str], *,
                 complete: bool = True, extra: dict | None = None) -> Path:
    """Record ``files`` (relative to ``folder``) as ``command``'s outputs, atomically."""
    folder = Path(folder)
    sizes: dict[str, int | None] = {}
    for rel in sorted(set(files)):
        try:
            sizes[rel] = (folder / rel).stat().st_size
        except OSError:
            sizes[rel] = None  # not there (yet): an incomplete marker lists files to come
    doc = {"format": FORMAT, "command": command, "complete": bool(complete), "files": sizes,
           **(extra or {})}
    p = marker_path(folder, command)
    write_json_atomic(p, doc)
    return p


def _rel(out: Path, p: str | Path) -> str:
    """``p`` relative to ``out`` (POSIX); ``p`` must lie inside ``out``."""
    try:
        return Path(p).relative_to(out).as_posix()
    except ValueError:
        return _resolve(p).relative_to(_resolve(out)).as_posix()


def claim_files(out: str | Path, command: str, targets: Iterable[str | Path], *,
                force: bool = False) -> None:
    """Check that ``command`` may write each of ``targets`` (paths inside ``out``).

    A target that exists is refused without ``force``, and refused even with ``force`` when
    ``command`` did not write it (see :func:`owned_files`).

    Raises:
        OutputExistsError: a target exists and may not be replaced.
        UnsafePathError: ``command``'s marker lists a file outside ``out``.
    """
    out = Path(out)
    mine = checked_owned(out, command) if out.is_dir() else set()
    for t in targets:
        t = Path(t)
        if not t.exists():
            continue
        if _rel(out, t) not in mine:
            raise OutputExistsError(
                f"{t} exists and was not written by `bddoia {command}`; move it away or choose "
                "another --out (--force replaces only files bddoia wrote)")
        if not force:
            raise OutputExistsError(f"{t} exists; pass --force to overwrite it or choose another "
                                    "--out")


def add_owned(out: str | Path, command: str, files: Iterable[str | Path]) -> Path:
    """Add ``files`` (inside ``out``) to ``command``'s marker, keeping what it listed before."""
    out = Path(out)
    rels = {_rel(out, f) for f in files}
    keep = {r for r in checked_owned(out, command) if (out / r).exists()}
    return write_marker(out, command, keep | rels)


def _rel_files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                  if p.is_file() or p.is_symlink())


def install_tree(built: str | Path, out: str | Path, command: str, *,
                 force: bool = False) -> list[str]:
    """Move every file of the staging folder ``built`` into ``out``, replacing only what
    ``command`` wrote there before; remove ``built``.

    Files of an earlier run of ``command`` that the new run does not write are deleted; files
    nobody (or another command) wrote are left alone, and one the new run would overwrite is
    refused. The marker lists the new files at the end.

    Returns:
        The relative paths written.

    Raises:
        OutputExistsError: a new file would replace a file ``command`` did not write, or
            ``out`` holds earlier outputs and ``force`` is false.
    """
    built, out = Path(built), Path(out)
    new = _rel_files(built)
    old = checked_owned(out, command) if out.is_dir() else set()
    if old and not force:
        raise OutputExistsError(f"{out} holds an earlier `bddoia {command}` output; pass --force "
                                "to replace it or choose another --out")
    where = f"`bddoia {command}` output {out}"
    for rel in new:  # a folder of OUT that is a symlink leading out is refused before any write
        contained(out, rel, source=where, hint="replace that symlinked folder by a real one")
    clash = [r for r in new if r not in old and (out / r).exists()]
    if clash:
        shown = ", ".join(clash[:5]) + (" …" if len(clash) > 5 else "")
        raise OutputExistsError(
            f"{out}: {shown} would be overwritten but was not written by `bddoia {command}`; "
            "move it away or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    # Old and new files are both "ours" until the move is done: an interrupted run leaves a
    # marker that lets the next run clean up everything it had started.
    write_marker(out, command, old | set(new), complete=False)
    for rel in new:
        replace_file(built / rel, out, rel, source=where)
    stale = sorted(old - set(new), key=lambda r: -r.count("/"))
    for rel in stale:
        remove_file(out, rel, source=marker_path(out, command), hint=_MARKER_HINT)
    remove_empty_dirs(out, stale)
    write_marker(out, command, new)
    remove_empty_dirs(built, new)
    with contextlib.suppress(OSError):
        built.rmdir()
    return new


def remove_owned(folder: str | Path, command: str) -> list[str]:
    """Delete the files ``command`` recorded in ``folder`` (and its marker); keep the rest.

    Returns:
        The relative paths removed, deepest first, then by name.
    """
    folder = Path(folder)
    files = sorted(checked_owned(folder, command), key=lambda r: (-r.count("/"), r))
    for rel in files:
        remove_file(folder, rel, source=marker_path(folder, command), hint=_MARKER_HINT)
    remove_empty_dirs(folder, files)
    remove_file(folder, marker_path(folder, command).name, source=folder)
    return files


# ----------------------------------------------------------------------------- completion
# A multi-file output (clean: manifest + duplicates + report; splits: three tables + two JSON)
# is complete only when its marker says so: the writer first marks the folder incomplete
# (:func:`begin_outputs`), writes the parts, then writes the marker with every part's size and
# sha256, last and atomically (:func:`commit_outputs`). Readers call :func:`require_complete`
# (``tables.read_table`` does) and refuse a folder whose marker is incomplete or disagrees with
# the files. A folder without any marker (made by hand, or before markers) is read as it is.


def file_sha256(p: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with Path(p).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def begin_outputs(folder: str | Path, command: str, files: Iterable[str]) -> Path:
    """Before writing ``files`` into ``folder``: mark ``command``'s output there incomplete.

    The marker lists the files of an earlier run and the new ones, so whatever happens next
    (disk full, SIGKILL) the folder reads as incomplete until :func:`commit_outputs`.
    """
    folder = Path(folder)
    old = checked_owned(folder, command) if folder.is_dir() else set()
    return write_marker(folder, command, old | set(files), complete=False)


def commit_outputs(folder: str | Path, command: str, files: Iterable[str]) -> Path:
    """After the last of ``files`` is written: the completion marker (sizes and sha256)."""
    folder = Path(folder)
    names = sorted(set(files))
    sha = {rel: file_sha256(folder / rel) for rel in names}
    return write_marker(folder, command, names, complete=True, extra={"sha256": sha})


def incomplete_reasons(folder: str | Path, command: str, *, verify: Iterable[str] = ()) -> list[str]:
    """Why ``command``'s output in ``folder`` is not complete ([] when it is, or has no marker).

    Every listed file must exist with its recorded size; those in ``verify`` also with their
    recorded sha256 (hashing is kept to the files actually read)."""
    folder = Path(folder)
    doc = read_marker(folder, command)
    if doc is None:
        return []
    sha = doc.get("sha256") if isinstance(doc.get("sha256"), dict) else None
    if doc.get("complete") and sha is None:
        return []  # an ownership-only marker (report, synth): no checksums to hold it to
    sha = sha or {}
    out: list[str] = []
    if not doc.get("complete"):
        out.append("its last run did not finish")
    missing, changed, outside = [], [], []
    want = set(verify)
    for rel, size in sorted(doc["files"].items()):
        if outside_reason(folder, rel, follow=True) is not None:
            outside.append(rel)  # never opened: a marker entry is not an instruction
            continue
        p = folder / rel
        if not p.is_file():
            missing.append(rel)
        elif doc.get("complete") and (p.stat().st_size != size or (
                rel in want and rel in sha and sha[rel] != file_sha256(p))):
            changed.append(rel)
    if missing:
        out.append(f"{', '.join(missing)} missing")
    if changed:
        out.append(f"{', '.join(changed)} changed since it was written")
    if outside:
        out.append(f"its marker lists {', '.join(map(repr, outside))} outside the folder")
    return out


def require_complete(path: str | Path, *, verify: bool = True) -> None:
    """Refuse to read ``path`` when it is part of an output whose marker is not complete.

    Raises:
        ManifestError: ``Error: <folder> is incomplete (<why>); re-run `bddoia <command>` ...``.
    """

    p = Path(path)
    folder = p.parent
    if not folder.is_dir():
        return
    for m in sorted(folder.glob(f"{MARKER_PREFIX}*{MARKER_SUFFIX}")):
        command = m.name[len(MARKER_PREFIX):-len(MARKER_SUFFIX)]
        doc = read_marker(folder, command)
        if doc is None or p.name not in doc["files"]:
            continue
        why = incomplete_reasons(folder, command, verify=[p.name] if verify else ())
        if why:
            raise ManifestError(
                f"{folder} is incomplete ({'; '.join(why)}); re-run `bddoia {command}` with "
                "--force to write it again")


def unfinished_writer(path: str | Path) -> str | None:
    """The command whose run writing ``path`` never finished (its marker lists ``path`` and still
    says incomplete), or None. Unlike :func:`require_complete`, sizes are not compared: a file
    a person edited after a finished run (a hand-fixed label in `bddoia apply`'s JSON) reads."""
    p = Path(path)
    folder = p.parent
    if not folder.is_dir():
        return None
    for m in sorted(folder.glob(f"{MARKER_PREFIX}*{MARKER_SUFFIX}")):
        command = m.name[len(MARKER_PREFIX):-len(MARKER_SUFFIX)]
        doc = read_marker(folder, command)
        if doc is not None and p.name in doc["files"] and doc.get("complete") is False:
            return command
    return None


__all__ = [
    "add_owned",
    "begin_outputs",
    "check_out",
    "checked_owned",
    "claim_files",
    "commit_outputs",
    "foreign_entries",
    "incomplete_reasons",
    "install_tree",
    "marker_path",
    "owned_files",
    "read_marker",
    "remove_owned",
    "require_complete",
    "unfinished_writer",
    "write_marker",
]
