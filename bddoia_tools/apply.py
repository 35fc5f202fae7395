"""``bddoia apply ROOT CORRECTIONS --out NEW_ROOT``: reviewed corrections into a corrected copy.

Corrections come as

- a table (``.csv`` or ``.parquet``) with columns ``split, file_name, label, value`` and an
  optional ``action``: ``set`` (default; ``label`` is a code such as ``A1``/``R7`` or a label
  name, ``value`` 0 or 1) or ``drop`` (remove the record; ``label``/``value`` empty); or
- a Label Studio JSON export (``.json``) of a project made from ``bddoia export --to
  labelstudio``: each task's latest non-cancelled annotation gives the 4 actions and the 21
  explanations (an unchosen control means all 0), and ``drop this image`` drops it.

The copy is in the released format: the six JSONs in ``NEW_ROOT`` and the images in
``NEW_ROOT/data/`` (hard links where the file system allows, else copies; ``link="symlink"``
for symbolic links). Image and annotation ids are list positions (``write_split``), so the
official OIA loader's ``annotations[img['id']]`` reads each record's own row. Records that
cannot be written in the released format (an annotation with no image entry, invalid label
vectors, a reason row without an image) are left out and listed in the change log. The source
is never modified. ``NEW_ROOT/changes.parquet`` and ``changes.csv`` list every change: ``split,
file_name, change`` (``set``, ``drop``, ``not_written``), ``label``, ``old``, ``new`` and
``source`` (the corrections file and row).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bddoia_tools.errors import BddoiaError, ConfigError
from bddoia_tools.export import LS_ACTIONS, LS_DROP, LS_EXPLANATIONS, LS_REVIEW
from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, LabelMap
from bddoia_tools.oia_format import IMAGE_DIR_NAME, Record, read_dataset, write_split
from bddoia_tools.outputs import add_owned, begin_outputs, check_out, claim_files
from bddoia_tools.schema import SPLITS, actions_file, reasons_file
from bddoia_tools.tables import sweep_stale_temps, write_bytes_atomic, write_parquet

COMMAND = "apply"
LINK_MODES: tuple[str, ...] = ("hardlink", "copy", "symlink")
CHANGES_FILE = "changes.parquet"
CHANGES_CSV = "changes.csv"
CHANGE_COLUMNS: tuple[str, ...] = ("split", "file_name", "change", "label", "old", "new",
                                   "source")


class CorrectionError(BddoiaError):
    """A corrections file names an unknown record or label, or a bad value."""


@dataclass(frozen=True)
class Correction:
    """One requested change. ``label`` is a label index (None for a drop)."""

    split: str
    file_name: str
    action: str  # "set" | "drop"
    label: int | None
    value: int | None
    source: str  # "<file>:row <n>" or "<file>:task <i>"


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
            df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except Exception as exc:  # any reader failure (pandas, pyarrow, decoding) is a bad file
        raise CorrectionError(f"{path}: cannot read the corrections table ({exc}); expected a "
                              "CSV or Parquet file with columns split, file_name, label, value"
                              ) from exc
    missing = [c for c in ("split", "file_name") if c not in df.columns]
    if "action" not in df.columns:
        missing += [c for c in ("label", "value") if c not in df.columns]
    if missing:
        raise CorrectionError(f"{path}: corrections table lacks columns {missing}; expected split,"
                              " file_name, label, value (and optionally action = set | drop)")
    out = []
    for i, row in enumerate(df.to_dict("records")):
        where = f"{path}: row {i + 1}" + ("" if path.suffix.lower() == ".parquet"
                                          else f" (line {i + 2})")
        split, fn = str(row["split"]).strip(), str(row["file_name"]).strip()
        if split not in SPLITS:
            raise CorrectionError(f"{where}: split {split!r} is not one of {', '.join(SPLITS)}")
        if not fn:
            raise CorrectionError(f"{where}: empty file_name; give the image's file name as in "
                                  "the annotation JSON")
        action = str(row.get("action") or "set").strip().lower() or "set"
        if action == "drop":
            out.append(Correction(split, fn, "drop", None, None, where))
        elif action == "set":
            if str(row.get("label", "")).strip() == "":
                raise CorrectionError(f"{where}: empty label; give a label code or name, or "
                                      "action=drop")
            out.append(Correction(split, fn, "set", _label_index(row["label"], label_map, where),
                                  _bit(row.get("value", ""), where), where))
        else:
            raise CorrectionError(f"{where}: action {action!r} is not 'set' or 'drop'")
    return out


def read_labelstudio_corrections(path: Path, label_map: LabelMap = DEFAULT_LABEL_MAP
                                 ) -> list[Correction]:
    """Corrections from a Label Studio JSON export of a ``bddoia export`` project: one ``set``
    per label of every reviewed task (``apply`` keeps only those that change a value)."""

    try:
        tasks = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorrectionError(f"{path}: not a readable JSON file ({exc}); export the Label "
                              "Studio project as JSON") from exc
    if not isinstance(tasks, list):
        raise CorrectionError(f"{path}: expected a list of tasks (Label Studio's JSON export), "
                              f"found {type(tasks).__name__}")
    names = {n: j for j, n in enumerate(label_map.names)}
    out: list[Correction] = []
    for i, task in enumerate(tasks):
        where = f"{path}: task {i}"
        data = task.get("data") if isinstance(task, dict) else None
        if not isinstance(data, dict) or "split" not in data or "file_name" not in data:
            raise CorrectionError(f"{where}: no data.split / data.file_name; this task was not "
                                  "made by `bddoia export --to labelstudio`")
        split, fn = str(data["split"]), str(data["file_name"])
        if split not in SPLITS:
            raise CorrectionError(f"{where}: split {split!r} is not one of {', '.join(SPLITS)}")
        anns = [a for a in task.get("annotations") or [] if isinstance(a, dict)
                and not a.get("was_cancelled")]
        if not anns:
            continue  # not reviewed
        result = anns[-1].get("result") or []
        chosen: dict[str, list[str]] = defaultdict(list)
        for item in result:
            if isinstance(item, dict) and item.get("type") == "choices":
                chosen[str(item.get("from_name"))] += list((item.get("value") or {})
                                                           .get("choices") or [])
        where = f"{where} ({split}/{fn})"
        if LS_DROP in chosen.get(LS_REVIEW, []):
            out.append(Correction(split, fn, "drop", None, None, where))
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
        out += [Correction(split, fn, "set", j, v, where) for j, v in enumerate(vec)]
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
                 label_map: LabelMap = DEFAULT_LABEL_MAP,
                 ) -> tuple[dict[str, list[Record]], list[dict[str, Any]]]:
    """Apply ``corrections`` to copies of ``records``; return (records to write per split, log).

    Raises:
        CorrectionError: a correction names no writable record, or two disagree.
    """
    codes = label_map.codes
    writable: dict[tuple[str, str], Record] = {}
    log: list[dict[str, Any]] = []
    by_split: dict[str, list[Record]] = defaultdict(list)
    for r in records:
        ok = r.has_image_entry and r.actions is not None and r.reasons is not None
        if ok and r.key not in writable:
            copy = Record(r.split, r.file_name, image_id=r.image_id, actions=list(r.actions),
                          reasons=list(r.reasons), confuse=r.confuse,
                          category_len=r.category_len, source=r.source)
            writable[r.key] = copy
            by_split[r.split].append(copy)
        else:
            why = (r.issues[0] if r.issues else "duplicate record")
            log.append({"split": r.split, "file_name": r.file_name, "change": "not_written",
                        "label": None, "old": None, "new": None,
                        "source": f"{r.source} ({why}: not writable in the released format)"})
    seen: dict[tuple[str, str, int | None], Correction] = {}
    dropped: set[tuple[str, str]] = set()
    for c in corrections:
        key = (c.split, c.file_name)
        rec = writable.get(key)
        if rec is None:
            raise CorrectionError(f"{c.source}: no record {c.split}/{c.file_name} with valid "
                                  "labels in the dataset; fix split/file_name (names are "
                                  "case-sensitive, as in the annotation JSON)")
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
        assert c.label is not None and c.value is not None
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


def _link(src: Path, dst: Path, mode: str) -> str:
    dst.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        dst.unlink()
    if mode == "symlink":
        os.symlink(src.resolve(), dst)
        return "symlink"
    if mode == "hardlink":
        try:
            os.link(src, dst)
            return "hardlink"
        except OSError:
            pass  # another file system, or links not allowed: copy
    shutil.copy2(src, dst)
    return "copy"


def apply_corrections(root: str | Path, corrections: str | Path, out: str | Path, *,
                      link: str = "hardlink", label_map: LabelMap = DEFAULT_LABEL_MAP,
                      force: bool = False) -> ApplyResult:
    """Write a corrected copy of the dataset at ``root`` into ``out`` (module docstring).

    Raises:
        CorrectionError: a bad corrections file (the message names the file, row and fix).
        OutputExistsError: ``out`` holds a dataset already and not ``force``, or files that
            ``bddoia apply`` did not write (see :mod:`bddoia_tools.outputs`).
        ConfigError: ``out`` is the source folder or inside it, or an unknown link mode.
        LayoutError, AnnotationError: the source dataset cannot be read.
    """
    import pandas as pd


    t0 = time.perf_counter()
    if link not in LINK_MODES:
        raise ConfigError(f"unknown --link {link!r}; choose {', '.join(LINK_MODES)}")
    out = Path(out)
    ds = read_dataset(root)
    img_src, ann_src = ds.layout.images_dir.resolve(), ds.layout.annotations_dir.resolve()
    out_r = out.resolve()
    # a copy beside or below the source's JSONs is fine; one that would write the source's own
    # files (its JSONs, its image folder) or into its image folder is not
    if out_r in (ann_src, img_src) or (out_r / IMAGE_DIR_NAME) == img_src or \
            img_src in out_r.parents:
        raise ConfigError(f"{out}: --out would write into the source dataset's annotation or "
                          "image folder; choose a new folder (the source is never modified)")
    check_out(out, command=COMMAND, inputs=[corrections], force=force)
    fixes = read_corrections(corrections, label_map)
    per_split, log = plan_changes(ds.records, fixes, label_map)
    images = [out / IMAGE_DIR_NAME / r.file_name for recs in per_split.values() for r in recs]
    tables = [out / f(s) for s in ds.splits for f in (actions_file, reasons_file)]
    tables += [out / CHANGES_FILE, out / CHANGES_CSV]
    claim_files(out, COMMAND, [*tables, *images], force=force)
    src_name = Path(corrections).name
    for e in log:
        e["source"] = str(e["source"]).replace(str(corrections), src_name)
    out.mkdir(parents=True, exist_ok=True)
    for folder in sorted({out, *(t.parent for t in tables)}):
        sweep_stale_temps(folder)  # a killed earlier apply's temps
    # incomplete until the last file is written (a full disk leaves nothing complete-looking)
    # (images included: a re-run with --force after a killed run may replace the links it made)
    begin_outputs(out, COMMAND, [t.relative_to(out).as_posix() for t in [*tables, *images]])
    linked: dict[str, int] = defaultdict(int)
    written_images: list[Path] = []
    for split in ds.splits:
        recs = per_split.get(split, [])
        for r in recs:
            src = ds.layout.images_dir / r.file_name.replace("\\", "/")
            if src.is_file():
                dst = out / IMAGE_DIR_NAME / r.file_name
                linked[_link(src, dst, link)] += 1
                written_images.append(dst)
            else:
                linked["missing"] += 1
        write_split(out, split, recs, seed=0)
    df = pd.DataFrame(log, columns=list(CHANGE_COLUMNS))
    df["old"] = df["old"].astype("Int8")
    df["new"] = df["new"].astype("Int8")
    write_parquet(out / CHANGES_FILE, df, {"command": "apply", "root": str(Path(root).resolve()),
                                           "corrections": str(Path(corrections).resolve())})
    write_bytes_atomic(out / CHANGES_CSV, df.to_csv(index=False).encode("utf-8"))
    add_owned(out, COMMAND, [*tables, *written_images])
    return ApplyResult(out=out, written={s: len(per_split.get(s, [])) for s in ds.splits},
                       changes=log, linked=dict(linked), seconds=time.perf_counter() - t0)
