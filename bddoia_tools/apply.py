"""``bddoia apply ROOT CORRECTIONS --out NEW_ROOT``: reviewed corrections into a corrected copy.

Corrections come as

- a table (``.csv`` or ``.parquet``) with columns ``split, file_name, label, value`` and an
  optional ``action``: ``set`` (default; ``label`` is a code such as ``A1``/``R7`` or a label
  name, ``value`` 0 or 1) or ``drop`` (remove the record; ``label``/``value`` empty); or
- a Label Studio JSON export (``.json``) of a project made from ``bddoia export --to
  labelstudio``: each task's latest non-cancelled annotation gives the 4 actions and the 21
  explanations (an unchosen control means all 0), and ``drop this image`` drops it. A result
  from a control ``bddoia export`` did not make (another project's export) is refused.

A correction names its record by ``released_split`` (the record's split in the released JSONs)
and ``file_name``; where it has no ``released_split`` its ``split`` is taken. A ``sha256``, where
given, must be the image's: a correction made for other pixels is refused. Rows that match no
writable record are all listed, each with why.

The copy is in the released format: the six JSONs in ``NEW_ROOT`` and the images in
``NEW_ROOT/data/`` (hard links where the file system allows, else copies). Image and
annotation ids are list positions (``write_split``), so the official OIA loader's
``annotations[img['id']]`` reads each record's own row. Records that cannot be written in the
released format (an annotation with no image entry, invalid label vectors, a reason row without
an image) and records whose image name or source is unsafe (absolute, ``..``, a symlink leading
out of the image folder) are left out and listed in the change log as ``not_written``. Every
link goes through :mod:`bddoia_tools.safe_paths`; the run holds ``NEW_ROOT``'s lock, and
``--force`` removes what an earlier apply wrote there and this one does not (a dropped image).
The source is never modified. ``NEW_ROOT/changes.parquet`` and ``changes.csv`` list every change: ``split,
file_name, change`` (``set``, ``drop``, ``not_written``), ``label``, ``old``, ``new`` and
``source`` (the corrections file and row).
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from bddoia_tools.errors import BddoiaError, ConfigError
from bddoia_tools.export import (
    LS_ACTIONS,
    LS_DROP,
    LS_EXPLANATIONS,
    LS_REVIEW,
    RELEASED_SPLIT,
    SHA256,
    csv_untext,
)
from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, LabelMap
from bddoia_tools.locking import output_lock
from bddoia_tools.oia_format import IMAGE_DIR_NAME, Record, read_dataset, write_split
from bddoia_tools.outputs import (
    begin_outputs,
    check_out,
    checked_owned,
    claim_files,
    file_sha256,
    marker_path,
    write_marker,
)
from bddoia_tools.safe_paths import (
    LINK_MODES,
    contained,
    entry_problem,
    link_file,
    outside_reason,
    remove_empty_dirs,
    remove_file,
)
from bddoia_tools.schema import SPLITS, actions_file, reasons_file
from bddoia_tools.tables import sweep_stale_temps, write_bytes_atomic, write_parquet

COMMAND = "apply"
#: The controls of a ``bddoia export --to labelstudio`` project; any other is refused.
LS_CONTROLS: tuple[str, ...] = (LS_ACTIONS, LS_EXPLANATIONS, LS_REVIEW)
#: A Label Studio export larger than this is refused (a real review is a few MB).
MAX_LS_BYTES = 512 * 2**20
#: Deepest nesting a Label Studio export may have (a task is 6 levels deep).
MAX_LS_DEPTH = 32
CHANGES_FILE = "changes.parquet"
CHANGES_CSV = "changes.csv"
CHANGE_COLUMNS: tuple[str, ...] = ("split", "file_name", "change", "label", "old", "new",
                                   "source")


class CorrectionError(BddoiaError):
    """A corrections file names an unknown record or label, or a bad value."""


@dataclass(frozen=True)
class Correction:
    """One requested change. ``label`` is a label index (None for a drop)."""

    split: str  # the released split (``released_split`` where the file gives it)
    file_name: str
    action: str  # "set" | "drop"
    label: int | None
    value: int | None
    source: str  # "<file>:row <n>" or "<file>:task <i>"
    sha256: str | None = None  # the image's sha256 as exported, checked where given


@dataclass
class ApplyResult:
    out: Path
    written: dict[str, int]
    changes: list[dict[str, Any]] = field(default_factory=list)
    linked: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def count(self, change: str) -> int:
        return sum(1 for c in self.changes if c["change"] == change)


# ----------------------------------------------------------------------------- reading corrections


def _label_index(text: Any, label_map: LabelMap, where: str) -> int:
    s = str(text).strip()
    codes, names = label_map.codes, label_map.names
    if s in codes:
        return codes.index(s)
    low = [n.lower() for n in names]
    if s.lower() in low:
        return low.index(s.lower())
    raise CorrectionError(f"{where}: unknown label {s!r}; use a code ({codes[0]}..{codes[3]}, "
                          f"{codes[4]}..{codes[-1]}) or a label name such as {names[1]!r}")


def _bit(v: Any, where: str) -> int:
    s = str(v).strip()
    if s in ("0", "1", "0.0", "1.0"):
        return int(float(s))
    if s.lower() in ("true", "false"):
        return int(s.lower() == "true")
    raise CorrectionError(f"{where}: value {v!r} is not 0 or 1; write 1 (label present) or 0 "
                          "(absent), or set action=drop to remove the record")


def _text(v: Any) -> str:
    """A cell or JSON value as stripped text ("" for missing: None, NaN)."""
    if v is None or (isinstance(v, float) and v != v):
        return ""
    return str(v).strip()


def _identity(row: Mapping[str, Any], where: str) -> tuple[str, str, str | None]:
    """(released split, file name, sha256 or None) of an exported record or a table row.

    ``released_split`` wins over ``split`` (a record reviewed in a re-split is still found
    in the released JSON it came from)."""
    released = _text(row.get(RELEASED_SPLIT))
    split = released or _text(row.get("split"))
    field_name = RELEASED_SPLIT if released else "split"
    if split not in SPLITS:
        raise CorrectionError(f"{where}: {field_name} {split!r} is not one of {', '.join(SPLITS)}")
    fn = row.get("file_name")
    if not isinstance(fn, str) or not fn.strip():
        raise CorrectionError(f"{where}: empty file_name; give the image's file name as in "
                              "the annotation JSON")
    sha = _text(row.get(SHA256)).lower() or None
    return split, fn.strip(), sha


def read_table_corrections(path: Path, label_map: LabelMap = DEFAULT_LABEL_MAP
                           ) -> list[Correction]:
    """Corrections from a CSV or Parquet table (see the module docstring).

    Raises:
        CorrectionError: missing columns, or a row with an unknown split, action, label or value.
    """
    import pandas as pd

    try:
        if path.suffix.lower() == ".parquet":
            df = pd.read_parquet(path)
        else:
            # text cells as `bddoia export` wrote them (review.csv): formula escapes undone
            df = pd.read_csv(path, dtype=str, keep_default_na=False).map(csv_untext)
    except Exception as exc:  # any reader failure (pandas, pyarrow, decoding) is a bad file
        raise CorrectionError(f"{path}: cannot read the corrections table ({exc}); expected a "
                              "CSV or Parquet file with columns split, file_name, label, value"
                              ) from exc
    missing = [c for c in ("split", "file_name") if c not in df.columns
               and not (c == "split" and RELEASED_SPLIT in df.columns)]
    if "action" not in df.columns:
        missing += [c for c in ("label", "value") if c not in df.columns]
    if missing:
        raise CorrectionError(f"{path}: corrections table lacks columns {missing}; expected split,"
                              " file_name, label, value (and optionally action = set | drop)")
    out = []
    for i, row in enumerate(df.to_dict("records")):
        where = f"{path}: row {i + 1}" + ("" if path.suffix.lower() == ".parquet"
                                          else f" (line {i + 2})")
        split, fn, sha = _identity(row, where)
        action = str(row.get("action") or "set").strip().lower() or "set"
        if action == "drop":
            out.append(Correction(split, fn, "drop", None, None, where, sha))
        elif action == "set":
            if str(row.get("label", "")).strip() == "":
                raise CorrectionError(f"{where}: empty label; give a label code or name, or "
                                      "action=drop")
            out.append(Correction(split, fn, "set", _label_index(row["label"], label_map, where),
                                  _bit(row.get("value", ""), where), where, sha))
        else:
            raise CorrectionError(f"{where}: action {action!r} is not 'set' or 'drop'")
    return out


def _json_depth(obj: Any) -> int:
    """How deeply ``obj`` nests lists and objects (iterative: never a RecursionError)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, dict | list):
            deepest = max(deepest, d)
            if d > MAX_LS_DEPTH:
                return d
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return deepest


def _load_labelstudio(path: Path) -> Any:
    """The parsed export, its size and depth bounded."""
    try:
        size = path.stat().st_size
        if size > MAX_LS_BYTES:
            raise CorrectionError(f"{path}: {size:,} bytes is larger than a Label Studio export "
                                  f"may be here ({MAX_LS_BYTES:,}); export only the reviewed "
                                  "tasks")
        with path.open("rb") as f:
            raw = f.read(MAX_LS_BYTES + 1)
        if len(raw) > MAX_LS_BYTES:
            raise CorrectionError(f"{path}: larger than a Label Studio export may be here "
                                  f"({MAX_LS_BYTES:,} bytes); export only the reviewed tasks")
        doc = json.loads(raw.decode("utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorrectionError(f"{path}: not a readable JSON file ({exc}); export the Label "
                              "Studio project as JSON") from exc
    except RecursionError as exc:
        raise CorrectionError(f"{path}: nested deeper than a Label Studio export may be "
                              f"({MAX_LS_DEPTH} levels); this is not a Label Studio export"
                              ) from exc
    if _json_depth(doc) > MAX_LS_DEPTH:
        raise CorrectionError(f"{path}: nested deeper than a Label Studio export may be "
                              f"({MAX_LS_DEPTH} levels); this is not a Label Studio export")
    return doc


def _expect(v: Any, kind: type | tuple[type, ...], where: str, what: str) -> Any:
    if not isinstance(v, kind) or isinstance(v, bool):
        want = "an object" if kind is dict else "a list" if kind is list else "text"
        raise CorrectionError(f"{where}: {what} is {type(v).__name__}, expected {want}; this "
                              "is not a Label Studio export of a `bddoia export` project")
    return v


def _or_empty(v: Any) -> Any:
    return [] if v is None else v


def _task_choices(task: dict, where: str) -> dict[str, list[str]] | None:
    """Control name -> chosen values of the task's latest non-cancelled annotation (None when
    it has none)."""
    anns = _expect(_or_empty(task.get("annotations")), list, where, "annotations")
    anns = [_expect(a, dict, where, f"annotations[{k}]") for k, a in enumerate(anns)]
    anns = [a for a in anns if not a.get("was_cancelled")]
    if not anns:
        return None
    result = _expect(_or_empty(anns[-1].get("result")), list, where, "result")
    chosen: dict[str, list[str]] = {}
    for k, item in enumerate(result):
        item = _expect(item, dict, where, f"result[{k}]")
        ctrl = item.get("from_name")
        values = chosen.setdefault(ctrl if isinstance(ctrl, str) else repr(ctrl), [])
        if item.get("type") != "choices":
            continue
        value = item.get("value")
        value = _expect({} if value is None else value, dict, where, f"result[{k}].value")
        for c in _expect(_or_empty(value.get("choices")), list, where,
                         f"result[{k}].value.choices"):
            values.append(_expect(c, str, where, f"result[{k}].value.choices item"))
    return chosen


def read_labelstudio_corrections(path: Path, label_map: LabelMap = DEFAULT_LABEL_MAP
                                 ) -> list[Correction]:
    """Corrections from a Label Studio JSON export of a ``bddoia export`` project: one ``set``
    per label of every reviewed task (``apply`` keeps only those that change a value).

    Raises:
        CorrectionError: not a readable JSON list of tasks, larger than :data:`MAX_LS_BYTES` or
            deeper than :data:`MAX_LS_DEPTH`, a field of the wrong type, a result from a control
            that ``bddoia export`` did not make (all such controls are named), a choice that is
            not a label name.
    """
    tasks = _load_labelstudio(path)
    if not isinstance(tasks, list):
        raise CorrectionError(f"{path}: expected a list of tasks (Label Studio's JSON export), "
                              f"found {type(tasks).__name__}")
    names = {n: j for j, n in enumerate(label_map.names)}
    reviewed: list[tuple[str, str, str | None, str, dict[str, list[str]]]] = []
    unknown: dict[str, str] = {}  # control -> the first task that has it
    for i, task in enumerate(tasks):
        where = f"{path}: task {i}"
        data = task.get("data") if isinstance(task, dict) else None
        if data is None and isinstance(task, dict) and "file_name" in task:
            # JSON-MIN puts the task's data fields at the top level and keeps no choices'
            # control types, so a control left empty cannot be told from one not exported
            raise CorrectionError(f"{where}: this is Label Studio's JSON-MIN export (data "
                                  "fields at the top level); export the project as JSON "
                                  "(Export -> JSON), which apply reads")
        if not isinstance(data, dict) or "file_name" not in data or not (
                "split" in data or RELEASED_SPLIT in data):
            raise CorrectionError(f"{where}: no data.split / data.file_name; this task was not "
                                  "made by `bddoia export --to labelstudio`")
        split, fn, sha = _identity(data, where)
        chosen = _task_choices(task, where)
        if chosen is None:
            continue  # not reviewed
        for ctrl in chosen:
            if ctrl not in LS_CONTROLS:
                unknown.setdefault(ctrl, where)
        reviewed.append((split, fn, sha, f"{where} ({split}/{fn})", chosen))
    if unknown:
        shown = ", ".join(f"{c!r} ({w.rsplit(': ', 1)[-1]})" for c, w in sorted(unknown.items()))
        raise CorrectionError(
            f"{path}: results from controls that `bddoia export` did not make: {shown}; its "
            f"project has only {', '.join(map(repr, LS_CONTROLS))} — export from the project "
            "made by `bddoia export --to labelstudio`")
    out: list[Correction] = []
    for split, fn, sha, where, chosen in reviewed:
        if LS_DROP in chosen.get(LS_REVIEW, []):
            out.append(Correction(split, fn, "drop", None, None, where, sha))
            continue
        vec = [0] * len(label_map.names)
        for ctrl, lo, hi in ((LS_ACTIONS, 0, N_ACTIONS),
                             (LS_EXPLANATIONS, N_ACTIONS, len(label_map.names))):
            for name in chosen.get(ctrl, []):
                j = names.get(name)
                if j is None or not lo <= j < hi:
                    raise CorrectionError(f"{where}: choice {name!r} of {ctrl!r} is not a label "
                                          "name of this label map; export and apply with the "
                                          "same --label-map")
                vec[j] = 1
        out += [Correction(split, fn, "set", j, v, where, sha) for j, v in enumerate(vec)]
    return out


def read_corrections(path: str | Path, label_map: LabelMap = DEFAULT_LABEL_MAP
                     ) -> list[Correction]:
    """Corrections from a table (.csv/.parquet) or a Label Studio export (.json)."""
    p = Path(path)
    if not p.is_file():
        raise CorrectionError(f"{p}: corrections file not found")
    if p.suffix.lower() == ".json":
        return read_labelstudio_corrections(p, label_map)
    return read_table_corrections(p, label_map)


# ----------------------------------------------------------------------------- pure core


def plan_changes(records: Sequence[Record], corrections: Sequence[Correction],
                 label_map: LabelMap = DEFAULT_LABEL_MAP, *,
                 unsafe: Mapping[tuple[str, str], str] | None = None,
                 image_sha256: Mapping[tuple[str, str], str] | None = None,
                 ) -> tuple[dict[str, list[Record]], list[dict[str, Any]]]:
    """Apply ``corrections`` to copies of ``records``; return (records to write per split, log).

    Args:
        records: the dataset's records (keys: released split, file name).
        corrections: the requested changes.
        label_map: for the label codes in the log.
        unsafe: records whose image may not be written (key -> why: its source resolves out of
            the image folder, ...); a name that is absolute or has ``..`` is unsafe anyway.
        image_sha256: the images' sha256, for the corrections that carry one.

    Raises:
        CorrectionError: rows that match no writable record (all listed, each with why), or two
            rows that disagree.
    """
    codes = label_map.codes
    unsafe = dict(unsafe or {})
    writable: dict[tuple[str, str], Record] = {}
    not_written: dict[tuple[str, str], str] = {}
    log: list[dict[str, Any]] = []
    by_split: dict[str, list[Record]] = defaultdict(list)
    for r in records:
        why_unsafe = unsafe.get(r.key) or (
            f"image name {problem}" if (problem := entry_problem(r.file_name)) else None)
        ok = r.has_image_entry and r.actions is not None and r.reasons is not None
        if ok and why_unsafe is None and r.key not in writable:
            copy = Record(r.split, r.file_name, image_id=r.image_id, actions=list(r.actions),
                          reasons=list(r.reasons), confuse=r.confuse,
                          category_len=r.category_len, source=r.source)
            writable[r.key] = copy
            by_split[r.split].append(copy)
        else:
            if why_unsafe is not None:
                why = f"unsafe path: {why_unsafe}: never written"
            else:
                why = f"{r.issues[0] if r.issues else 'duplicate record'}: not writable in the " \
                    "released format"
            not_written.setdefault(r.key, why)
            log.append({"split": r.split, "file_name": r.file_name, "change": "not_written",
                        "label": None, "old": None, "new": None,
                        "source": f"{r.source} ({why})"})
    unmatched: list[str] = []
    for c in corrections:
        key = (c.split, c.file_name)
        if key not in writable:
            why = not_written.get(key, "no such record in the released JSONs")
            unmatched.append(f"{c.source}: {c.split}/{c.file_name}: {why}")
        elif c.sha256 is not None and image_sha256 is not None and \
                image_sha256.get(key) not in (None, c.sha256):
            unmatched.append(f"{c.source}: {c.split}/{c.file_name}: the image's sha256 is not "
                             "the exported one (the image changed since the export)")
    if unmatched:
        rows = list(dict.fromkeys(unmatched))  # a Label Studio task gives 25 rows: once each
        shown, more = "; ".join(rows[:10]), len(rows) - 10
        raise CorrectionError(
            f"{len(rows)} correction(s) match no writable record — {shown}"
            + (f"; … and {more} more" if more > 0 else "")
            + "; fix split/file_name (names are case-sensitive, as in the annotation JSON), or "
            "drop those rows")
    seen: dict[tuple[str, str, int | None], Correction] = {}
    dropped: set[tuple[str, str]] = set()
    for c in corrections:
        key = (c.split, c.file_name)
        rec = writable[key]
        prev = seen.get((c.split, c.file_name, c.label))
        if prev is not None and (prev.action, prev.value) != (c.action, c.value):
            raise CorrectionError(f"{c.source}: disagrees with {prev.source} for {c.split}/"
                                  f"{c.file_name}; keep one of the two rows")
        seen[(c.split, c.file_name, c.label)] = c
        if c.action == "drop":
            if key not in dropped:
                dropped.add(key)
                log.append({"split": c.split, "file_name": c.file_name, "change": "drop",
                            "label": None, "old": None, "new": None, "source": c.source})
            continue
        if c.label is None or c.value is None:
            raise CorrectionError(f"{c.source}: a set without a label or value")
        vec, j = (rec.actions, c.label) if c.label < N_ACTIONS else (rec.reasons,
                                                                     c.label - N_ACTIONS)
        old = vec[j]
        if old != c.value:
            vec[j] = c.value
            log.append({"split": c.split, "file_name": c.file_name, "change": "set",
                        "label": codes[c.label], "old": int(old), "new": int(c.value),
                        "source": c.source})
    for c in corrections:
        if c.action == "set" and (c.split, c.file_name) in dropped:
            raise CorrectionError(f"{c.source}: changes a label of {c.split}/{c.file_name}, "
                                  "which another row drops; keep either the drop or the change")
    out = {s: [r for r in recs if r.key not in dropped] for s, recs in by_split.items()}
    return out, log


# ----------------------------------------------------------------------------- I/O edge


def _image_entry(file_name: str) -> str:
    """A record's image, relative to the dataset folder (``data/<name>``, POSIX)."""
    return (PurePosixPath(IMAGE_DIR_NAME) / file_name.replace("\\", "/")).as_posix()


def _refuse_source_folders(out: Path, images_dir: Path, ann_dir: Path) -> None:
    """``out`` must not be the source's annotation or image folder, nor lie in the image
    folder; ``out/data`` (resolved: it may be a symlink) must neither lie in the source image
    folder nor hold it."""
    img_src, ann_src = Path(os.path.realpath(images_dir)), Path(os.path.realpath(ann_dir))
    out_r = Path(os.path.realpath(out))
    data_r = Path(os.path.realpath(out / IMAGE_DIR_NAME))

    def within(a: Path, b: Path) -> bool:
        return a == b or b in a.parents

    if out_r in (ann_src, img_src) or within(data_r, img_src) or within(img_src, data_r) or \
            within(out_r, img_src):
        raise ConfigError(f"{out}: --out would write into the source dataset's annotation or "
                          f"image folder (its {IMAGE_DIR_NAME}/ resolves to {data_r}); choose a "
                          "new folder (the source is never modified)")


def apply_corrections(root: str | Path, corrections: str | Path, out: str | Path, *,
                      link: str = "hardlink", label_map: LabelMap = DEFAULT_LABEL_MAP,
                      force: bool = False) -> ApplyResult:
    """Write a corrected copy of the dataset at ``root`` into ``out`` (module docstring).

    Raises:
        CorrectionError: a bad corrections file (the message names the file, row and fix).
        OutputExistsError: ``out`` holds a dataset already and not ``force``, or files that
            ``bddoia apply`` did not write (see :mod:`bddoia_tools.outputs`).
        ConfigError: ``out`` is the source folder or inside it, or an unknown link mode.
        UnsafePathError: a folder of ``out`` is a symlink leading out of it, or its marker
            lists a file outside it.
        LockError: another run holds ``out``.
        LayoutError, AnnotationError: the source dataset cannot be read.
    """
    import pandas as pd

    t0 = time.perf_counter()
    if link not in LINK_MODES:
        raise ConfigError(f"unknown --link {link!r}; choose {', '.join(LINK_MODES)}")
    out = Path(out)
    ds = read_dataset(root)
    images_dir = ds.layout.images_dir
    _refuse_source_folders(out, images_dir, ds.layout.annotations_dir)
    check_out(out, command=COMMAND, inputs=[corrections], force=force)
    fixes = read_corrections(corrections, label_map)
    with output_lock(out, COMMAND):
        _refuse_source_folders(out, images_dir, ds.layout.annotations_dir)
        # an image whose name or source leads out of the image folder is never written
        unsafe = {r.key: why for r in ds.records if r.has_image_entry
                  and (why := outside_reason(images_dir, r.file_name.replace("\\", "/"),
                                             follow=True)) is not None}
        wanted = {(c.split, c.file_name) for c in fixes if c.sha256 is not None}
        shas = {}
        for r in ds.records:
            src = images_dir / r.file_name.replace("\\", "/")
            if r.key in wanted and r.key not in unsafe and src.is_file():
                shas[r.key] = file_sha256(src)
        per_split, log = plan_changes(ds.records, fixes, label_map, unsafe=unsafe,
                                      image_sha256=shas)
        where = f"`bddoia apply` output {out}"
        images = [_image_entry(r.file_name) for recs in per_split.values() for r in recs]
        for rel in images:  # a folder of OUT that is a symlink leading out: before any write
            contained(out, rel, source=where, hint="replace that symlinked folder by a real one")
        tables = [f(s) for s in ds.splits for f in (actions_file, reasons_file)]
        tables += [CHANGES_FILE, CHANGES_CSV]
        old = checked_owned(out, COMMAND)
        claim_files(out, COMMAND, [out / t for t in [*tables, *images]], force=force)
        src_name = Path(corrections).name
        for e in log:
            e["source"] = str(e["source"]).replace(str(corrections), src_name)
        for folder in sorted({out, *((out / t).parent for t in [*tables, *images])}):
            sweep_stale_temps(folder)  # a killed earlier apply's temps
        # incomplete until the last file is written (a full disk leaves nothing complete-looking)
        # (images included: a re-run with --force after a killed run may replace the links it
        # made, and it removes what the killed run wrote and this one does not)
        begin_outputs(out, COMMAND, [*tables, *images])
        linked: dict[str, int] = defaultdict(int)
        written: list[str] = []
        for split in ds.splits:
            recs = per_split.get(split, [])
            for r in recs:
                name = r.file_name.replace("\\", "/")
                if (images_dir / name).is_file():
                    rel = _image_entry(r.file_name)
                    linked[link_file(images_dir, name, out, rel, mode=link,
                                     source=f"{r.source} ({split}/{r.file_name})")] += 1
                    written.append(rel)
                else:
                    linked["missing"] += 1
            write_split(out, split, recs, seed=0)
        df = pd.DataFrame(log, columns=list(CHANGE_COLUMNS))
        df["old"] = df["old"].astype("Int8")
        df["new"] = df["new"].astype("Int8")
        write_parquet(out / CHANGES_FILE, df, {"command": "apply",
                                               "root": str(Path(root).resolve()),
                                               "corrections": str(Path(corrections).resolve())})
        write_bytes_atomic(out / CHANGES_CSV, df.to_csv(index=False).encode("utf-8"))
        new = {*tables, *written}
        stale = sorted(old - new, key=lambda r: -r.count("/"))
        for rel in stale:  # an earlier apply's files this one does not write (a dropped image)
            remove_file(out, rel, source=marker_path(out, COMMAND))
        remove_empty_dirs(out, stale)
        write_marker(out, COMMAND, new)
    return ApplyResult(out=out, written={s: len(per_split.get(s, [])) for s in ds.splits},
                       changes=log, linked=dict(linked), seconds=time.perf_counter() - t0)
