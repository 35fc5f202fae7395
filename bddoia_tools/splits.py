"""Leakage-free, stratified, deterministic train/val/test splits of a cleaned manifest.

``bddoia splits OUT`` reads ``OUT/manifest.parquet`` (kept records only) and
``OUT/duplicates.parquet`` (written by ``bddoia clean``) and writes
``OUT/splits/{train,val,test}.parquet``, ``OUT/splits/leakage.json`` and
``OUT/splits/distribution.json`` (docs/SPLITS.md, docs/CONTRACTS.md).

The core is pure:

- :func:`assign_groups` joins records into *groups*, the units that are assigned whole: a
  union-find over shared source videos, duplicate groups and duplicate pairs.
- :func:`~bddoia_tools.stratify.iterative_stratification` assigns groups to splits (Sechidis et
  al. 2011, over groups), keeping the share of every action combination and every explanation
  in every split; :func:`~bddoia_tools.stratify.refine_assignment` then moves single groups
  while that lowers the imbalance (:mod:`bddoia_tools.stratify`).
- :func:`resolve_original` keeps the released assignment and moves or drops the members of a
  group that spans splits.
- :func:`~bddoia_tools.split_checks.find_leaks` counts cross-split near-duplicate pairs and
  shared source videos; :func:`~bddoia_tools.split_checks.label_distribution` gives per-split
  label counts and shares (:mod:`bddoia_tools.split_checks`).

:func:`make_splits` chains them; :func:`run_splits` adds reading and atomic writing.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from bddoia_tools.dup_groups import UnionFind
from bddoia_tools.errors import ConfigError, ManifestError, OutputExistsError
from bddoia_tools.labels import (
    DEFAULT_LABEL_MAP,
    LABEL_CODES,
    N_ACTIONS,
    N_REASONS,
    LabelMap,
)
from bddoia_tools.locking import output_lock
from bddoia_tools.oia_format import source_video_id as _video_of
from bddoia_tools.outputs import begin_outputs, check_out, commit_outputs
from bddoia_tools.safe_paths import contained
from bddoia_tools.schema import (
    CLEAN_REPORT_FILE,
    DISTRIBUTION_FILE,
    DUPLICATES_FILE,
    LEAKAGE_FILE,
    MANIFEST_FILE,
    SPLIT_PREFERENCE,
    SPLITS,
    SPLITS_DIR,
)
from bddoia_tools.split_checks import LIST_CAP, capped, find_leaks, label_distribution
from bddoia_tools.stratify import (
    ACTION_COMBOS,
    iterative_stratification,
    refine_assignment,
    stratification_matrix,
)
from bddoia_tools.tables import (
    ensure_writable,
    hash_files,
    is_missing,
    provenance,
    read_parquet_meta,
    read_table,
    sweep_stale_temps,
    write_json_atomic,
    write_parquet,
)

COMMAND = "splits"
MODES: tuple[str, ...] = ("resplit", "original")
LEAK_POLICIES: tuple[str, ...] = ("move", "drop")
DEFAULT_RATIOS: tuple[float, float, float] = (0.7, 0.1, 0.2)  # the HRI '24 re-split

#: Manifest columns this stage reads (a subset of schema.MANIFEST_COLUMNS).
REQUIRED_MANIFEST_COLUMNS: tuple[str, ...] = (
    "split",
    "file_name",
    "source_video_id",
    "actions",
    "reasons",
    "sha256",
    "width",
    "height",
    "dup_group",
    "keep",
)
DUPLICATES_COLUMNS: tuple[str, ...] = ("a_split", "a_file", "b_split", "b_file", "kind", "distance")

#: Schema of every ``OUT/splits/<split>.parquet`` (docs/CONTRACTS.md), in column order.
SPLIT_SCHEMA = pa.schema(
    [
        ("split", pa.string()),  # the split this table is (assigned by this stage)
        ("file_name", pa.string()),
        ("image_path", pa.string()),  # relative to config.root, POSIX, e.g. "data/x.jpg"
        ("source_video_id", pa.string()),
        ("dup_group", pa.int64()),  # null for unique records (copied from the manifest)
        ("group_id", pa.string()),  # the unit assigned whole (see assign_groups)
        ("original_split", pa.string()),  # the released split (the manifest's `split`)
        ("actions", pa.list_(pa.int8())),  # (4)
        ("reasons", pa.list_(pa.int8())),  # (21)
        ("sha256", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("weight", pa.float32()),  # 1.0; phase 2 fills it from the audit
    ]
)
SPLIT_COLUMNS: tuple[str, ...] = tuple(SPLIT_SCHEMA.names)


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SplitConfig:
    """How to split. Validated on construction (:class:`ConfigError`).

    Attributes:
        mode: ``resplit`` assigns whole groups anew with iterative stratification (what the
            HRI '24 paper did); ``original`` keeps the released assignment and repairs leaks.
        ratios: train/val/test shares for ``resplit``: 3 positive numbers summing to 1.
        seed: seeds the group order and tie-breaking of ``resplit`` (``original`` is seed-free).
        leak_policy: ``original`` only: ``move`` puts every member of a group that spans splits
            into the group's majority split; ``drop`` keeps the majority split's members and
            drops the others.
    """

    mode: str = "resplit"
    ratios: tuple[float, float, float] = DEFAULT_RATIOS
    seed: int = 0
    leak_policy: str = "move"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if self.leak_policy not in LEAK_POLICIES:
            raise ConfigError(
                f"leak_policy {self.leak_policy!r}: expected one of {', '.join(LEAK_POLICIES)}"
            )
        object.__setattr__(self, "ratios", validate_ratios(self.ratios))

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "ratios": list(self.ratios),
            "seed": self.seed,
            "leak_policy": self.leak_policy,
        }


def validate_ratios(ratios: Sequence[float]) -> tuple[float, float, float]:
    """Check train/val/test ratios: 3 finite positive numbers summing to 1 within 1e-6.

    Raises:
        ConfigError: with the offending values.
    """
    vals = tuple(float(r) for r in ratios)
    if len(vals) != len(SPLITS):
        raise ConfigError(f"ratios {list(vals)}: expected {len(SPLITS)} numbers (train,val,test)")
    if not all(math.isfinite(r) and r > 0 for r in vals):
        raise ConfigError(f"ratios {list(vals)}: every ratio must be a positive number")
    if abs(sum(vals) - 1.0) > 1e-6:
        raise ConfigError(f"ratios {list(vals)}: they sum to {sum(vals):.6g}, not 1")
    return vals  # type: ignore[return-value]


def parse_ratios(text: str) -> tuple[float, float, float]:
    """``"0.7,0.1,0.2"`` -> ``(0.7, 0.1, 0.2)``, validated (:class:`ConfigError`)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError as exc:
        raise ConfigError(f"ratios {text!r}: expected 3 comma-separated numbers such as "
                          "0.7,0.1,0.2") from exc
    return validate_ratios(vals)


# ----------------------------------------------------------------------------- input


@dataclass
class SplitInput:
    """What :func:`load_inputs` read: every manifest row, the duplicate pairs and the config.

    ``records`` holds every manifest row (kept and dropped) with ``split``, ``file_name``,
    ``source_video_id`` (filled from the file name where null), ``dup_group`` (Int64),
    ``keep``, ``sha256``, ``width``, ``height``; ``actions``/``reasons`` are the validated label
    matrices (rows of dropped records are zeros). ``pairs`` has the columns of
    :data:`DUPLICATES_COLUMNS` (empty when ``duplicates.parquet`` is absent).
    """

    records: pd.DataFrame
    actions: np.ndarray  # (N, 4) int8; zeros for dropped rows
    reasons: np.ndarray  # (N, 21) int8; zeros for dropped rows
    pairs: pd.DataFrame
    root: str
    images_dir: str
    input_hash: str = ""
    manifest_path: Path | None = None
    duplicates_path: Path | None = None
    notices: list[str] = field(default_factory=list)


def _fix_clean(out_dir: Path) -> str:
    return f"run `bddoia clean ROOT --out {out_dir}` first"


def load_inputs(out_dir: str | Path) -> SplitInput:
    """Read and validate ``OUT/manifest.parquet`` and (if present) ``OUT/duplicates.parquet``.

    Raises:
        ManifestError: missing/unreadable manifest, missing columns, no rows, no kept rows,
            a kept record with invalid labels, or a manifest without its ``config`` metadata.
    """
    out_dir = Path(out_dir)
    mpath = out_dir / MANIFEST_FILE
    if not mpath.is_file():
        raise ManifestError(f"{mpath}: manifest not found; {_fix_clean(out_dir)}")
    df = read_table(mpath, what="manifest")
    missing = [c for c in REQUIRED_MANIFEST_COLUMNS if c not in df.columns]
    if missing:
        raise ManifestError(
            f"{mpath}: manifest lacks columns {missing}; it was not written by this version of "
            f"`bddoia clean`; {_fix_clean(out_dir)}"
        )
    if len(df) == 0:
        raise ManifestError(f"{mpath}: manifest has no records; {_fix_clean(out_dir)} on a "
                            "dataset folder that holds annotation files")
    root, images_dir = _manifest_paths(mpath, out_dir)
    rec = _records(df, mpath, out_dir)
    kept = rec["keep"].to_numpy()
    actions = _label_column(df["actions"], kept, N_ACTIONS, "actions", rec, mpath)
    reasons = _label_column(df["reasons"], kept, N_REASONS, "reasons", rec, mpath)

    notices: list[str] = []
    dpath = out_dir / DUPLICATES_FILE
    found = dpath if dpath.is_file() else None
    if found is not None:
        pairs = _read_pairs(found, out_dir)
    else:
        pairs = pd.DataFrame({c: pd.Series(dtype=object) for c in DUPLICATES_COLUMNS})
        pairs["distance"] = pairs["distance"].astype(float)
        notices.append(f"{dpath} not found: near duplicates are grouped by dup_group only")
    return SplitInput(
        records=rec,
        actions=actions,
        reasons=reasons,
        pairs=pairs.reset_index(drop=True),
        root=root,
        images_dir=images_dir,
        input_hash=hash_files([mpath] if found is None else [mpath, found]),
        manifest_path=mpath,
        duplicates_path=found,
        notices=notices,
    )


def _manifest_paths(mpath: Path, out_dir: Path) -> tuple[str, str]:
    """``config.root`` and ``config.images_dir`` of the manifest's metadata (for image paths)."""
    try:
        meta = read_parquet_meta(mpath)
    except (OSError, ValueError) as exc:
        raise ManifestError(f"{mpath}: unreadable metadata ({exc}); {_fix_clean(out_dir)}") from exc
    config = meta.get("config") if isinstance(meta, dict) else None
    config = config if isinstance(config, dict) else {}
    root, images_dir = config.get("root"), config.get("images_dir")
    if not isinstance(root, str) or not isinstance(images_dir, str):
        raise ManifestError(
            f"{mpath}: metadata lacks config.root / config.images_dir (needed for image paths); "
            f"{_fix_clean(out_dir)}"
        )
    return root, images_dir


def _records(df: pd.DataFrame, mpath: Path, out_dir: Path) -> pd.DataFrame:
    """The columns of :class:`SplitInput`'s ``records``, checked: some record kept, kept records
    in known splits with a file name each, kept once."""
    rec = pd.DataFrame(
        {
            "split": df["split"].astype(object).where(df["split"].notna(), None),
            "file_name": df["file_name"].astype(object).where(df["file_name"].notna(), None),
        }
    )
    keep = df["keep"]
    if keep.isna().any():
        raise ManifestError(f"{mpath}: column `keep` has nulls; {_fix_clean(out_dir)}")
    rec["keep"] = keep.astype(bool).to_numpy()
    kept = rec["keep"].to_numpy()
    if not kept.any():
        raise ManifestError(
            f"{mpath}: no kept records (all {len(df)} have a dropping issue); see "
            f"{out_dir / CLEAN_REPORT_FILE} for why, fix the dataset and re-run `bddoia clean`"
        )
    bad_split = sorted({str(s) for s in rec.loc[kept, "split"] if s not in SPLITS})
    if bad_split:
        raise ManifestError(f"{mpath}: kept records have unknown splits {bad_split}; expected "
                            f"{', '.join(SPLITS)}")
    names = rec.loc[kept, "file_name"]
    if names.isna().any():
        raise ManifestError(f"{mpath}: a kept record has no file_name; {_fix_clean(out_dir)}")
    dup_names = names[names.duplicated()]
    if len(dup_names):
        raise ManifestError(
            f"{mpath}: {len(dup_names)} file names are kept more than once (e.g. "
            f"{dup_names.iloc[0]!r}); one image must be kept once; re-run `bddoia clean`"
        )
    vids = df["source_video_id"].astype(object).where(df["source_video_id"].notna(), None)
    rec["source_video_id"] = [
        v if isinstance(v, str) and v else (_video_of(f) if isinstance(f, str) else None)
        for v, f in zip(vids, rec["file_name"], strict=True)
    ]
    for col in ("dup_group", "width", "height"):
        try:
            rec[col] = pd.to_numeric(df[col]).astype("Int64")
        except (TypeError, ValueError) as exc:
            raise ManifestError(f"{mpath}: column `{col}` is not integer ({exc})") from exc
    rec["sha256"] = df["sha256"].astype(object).where(df["sha256"].notna(), None)
    return rec


def _read_pairs(dpath: Path, out_dir: Path) -> pd.DataFrame:
    """``duplicates.parquet`` with the columns of :data:`DUPLICATES_COLUMNS`."""
    pairs = read_table(dpath, what="duplicate pairs")
    miss = [c for c in DUPLICATES_COLUMNS if c not in pairs.columns]
    if miss:
        raise ManifestError(f"{dpath}: duplicate pairs lack columns {miss}; "
                            f"{_fix_clean(out_dir)}")
    pairs = pairs[list(DUPLICATES_COLUMNS)].copy()
    for c in ("a_split", "a_file", "b_split", "b_file", "kind"):
        pairs[c] = pairs[c].astype(object).where(pairs[c].notna(), None)
    pairs["distance"] = pd.to_numeric(pairs["distance"]).astype(float)
    return pairs


def _label_column(col: pd.Series, kept: np.ndarray, n: int, what: str, rec: pd.DataFrame,
                  path: Path) -> np.ndarray:
    """(N, n) int8 labels; rows of dropped records are zeros. Raises on a bad kept row."""
    out = np.zeros((len(col), n), dtype=np.int8)
    for i in np.flatnonzero(kept):
        v = col.iloc[i]
        arr = None if v is None else np.asarray(v)
        ok = (
            arr is not None
            and arr.shape == (n,)
            and np.issubdtype(arr.dtype, np.number)
            and bool(np.isin(arr, (0, 1)).all())
        )
        if not ok:
            key = f"{rec['split'].iloc[i]}/{rec['file_name'].iloc[i]}"
            shown = v if arr is None else arr.tolist()  # a list, not a multi-line array repr
            raise ManifestError(
                f"{path}: kept record {key} has invalid {what} {shown!r} (expected {n} values of "
                "0/1); the manifest is inconsistent; re-run `bddoia clean`"
            )
        out[i] = arr.astype(np.int8)
    return out


# ----------------------------------------------------------------------------- groups


def pair_indices(records: pd.DataFrame, pairs: pd.DataFrame) -> tuple[np.ndarray, int]:
    """Row indices ``(P, 2)`` of the pairs whose both ends are manifest records; and the number
    of pairs that name a record not in the manifest (ignored)."""
    idx, rows = _pair_rows(records, pairs)
    return idx, len(pairs) - len(rows)


def _pair_rows(records: pd.DataFrame, pairs: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pair_indices`' ``(P, 2)`` record indices, and the ``(P,)`` row of ``pairs`` each
    one comes from."""
    index: dict[tuple[Any, Any], int] = {}
    keep = records["keep"].tolist()
    for i, key in enumerate(zip(records["split"], records["file_name"], strict=True)):
        j = index.get(key)
        if j is None or (keep[i] and not keep[j]):  # a repeated key names its kept record
            index[key] = i
    out, rows = [], []
    for p, key in enumerate(zip(pairs["a_split"], pairs["a_file"], pairs["b_split"],
                                pairs["b_file"], strict=True)):
        ia, ib = index.get(key[:2]), index.get(key[2:])
        if ia is not None and ib is not None:
            out.append((ia, ib))
            rows.append(p)
    return np.asarray(out, dtype=np.int64).reshape(-1, 2), np.asarray(rows, dtype=np.int64)


def assign_groups(records: pd.DataFrame, pair_idx: np.ndarray) -> np.ndarray:
    """The group of every kept record: the units a split assigns whole.

    A union-find over *all* manifest rows (kept and dropped) links records that share a
    ``source_video_id``, a ``dup_group`` or a duplicate pair. Dropped records take part, so two
    kept records that are each a near duplicate of the same dropped image end up together. A
    group's id is the smallest ``source_video_id`` among its kept members (unique, since each
    video lies in one group, and independent of the seed).

    Args:
        records: rows with ``source_video_id``, ``dup_group``, ``keep``.
        pair_idx: ``(P, 2)`` row indices of duplicate pairs (:func:`pair_indices`).

    Returns:
        ``(N,)`` object array: the group id of each kept row, None for dropped rows.
    """
    n = len(records)
    uf = UnionFind(n)
    for col in ("source_video_id", "dup_group"):
        first: dict[Any, int] = {}
        for i, v in enumerate(records[col]):
            if is_missing(v):
                continue
            j = first.setdefault(v, i)
            if j != i:
                uf.union(i, j)
    for a, b in pair_idx:
        uf.union(int(a), int(b))
    keep = records["keep"].to_numpy()
    vids = records["source_video_id"].tolist()
    best: dict[int, str] = {}
    roots = [uf.find(i) for i in range(n)]
    for i in np.flatnonzero(keep):
        r, v = roots[i], vids[i]
        if r not in best or v < best[r]:
            best[r] = v
    return np.array([best[roots[i]] if keep[i] else None for i in range(n)], dtype=object)


# ----------------------------------------------------------------------------- original mode


def resolve_original(
    group_ids: Sequence[str], splits: Sequence[str], policy: str
) -> tuple[list[str | None], list[dict[str, Any]]]:
    """Keep the released splits; repair each group whose members lie in more than one split.

    The group goes to its majority split (ties: :data:`bddoia_tools.schema.SPLIT_PREFERENCE`, test first). ``move``
    reassigns the other members there; ``drop`` drops them (None).

    Returns:
        The new split per record (None = dropped) and one entry per repaired group:
        ``{"group_id", "splits": {split: n}, "to", "moved"|"dropped": n}``.
    """
    members: dict[str, list[int]] = defaultdict(list)
    for i, g in enumerate(group_ids):
        members[g].append(i)
    out: list[str | None] = list(splits)
    repaired = []
    for g in sorted(members):
        idx = members[g]
        per = {s: 0 for s in SPLITS}
        for i in idx:
            per[splits[i]] += 1
        if sum(1 for v in per.values() if v) < 2:
            continue
        to = max(SPLIT_PREFERENCE, key=lambda s, per=per: (per[s], -SPLIT_PREFERENCE.index(s)))
        n_other = 0
        for i in idx:
            if splits[i] != to:
                out[i] = to if policy == "move" else None
                n_other += 1
        repaired.append({
            "group_id": g,
            "splits": {s: v for s, v in per.items() if v},
            "to": to,
            ("moved" if policy == "move" else "dropped"): n_other,
        })
    return out, repaired


# ----------------------------------------------------------------------------- the pipeline


@dataclass
class SplitResult:
    """Everything :func:`make_splits` decided; :func:`write_outputs` writes it.

    ``tables`` maps each split to its table (columns :data:`SPLIT_COLUMNS`, sorted by
    ``file_name``); ``leakage`` and ``distribution`` are the JSON documents.
    """

    config: SplitConfig
    tables: dict[str, pd.DataFrame]
    leakage: dict[str, Any]
    distribution: dict[str, Any]
    notices: list[str] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)

    @property
    def sizes(self) -> dict[str, int]:
        return {s: len(t) for s, t in self.tables.items()}


def image_path(root: str, images_dir: str, file_name: str) -> str:
    """The image's path relative to the dataset root, POSIX style (``data/x.jpg``)."""
    rel = os.path.relpath(images_dir, root) if os.path.isabs(images_dir) else images_dir
    rel = PurePosixPath(*Path(rel).parts) if rel not in ("", ".") else PurePosixPath()
    return str(rel / file_name.replace("\\", "/"))


def make_splits(
    inp: SplitInput, config: SplitConfig, label_map: LabelMap = DEFAULT_LABEL_MAP
) -> SplitResult:
    """Group, assign, check for leaks and describe: the pure core of ``bddoia splits``.

    Raises:
        RuntimeError: the result leaks (a bug: the toolkit's splits are leak-free by design).
    """
    rec = inp.records
    notices = list(inp.notices)
    pair_idx, rows = _pair_rows(rec, inp.pairs)
    known_pairs = inp.pairs.iloc[rows].reset_index(drop=True)  # row p describes pair_idx[p]
    unknown = len(inp.pairs) - len(rows)
    if unknown:
        notices.append(f"{unknown} duplicate pairs name records not in the manifest; ignored")
    groups = assign_groups(rec, pair_idx)
    files = rec["file_name"].tolist()
    released_all = rec["split"].tolist()
    # the result does not depend on the order of kept: every step below counts, or sorts
    kept = np.flatnonzero(rec["keep"].to_numpy())
    released: list[str | None] = [None] * len(rec)
    for i in kept:
        released[i] = released_all[i]

    input_leaks = find_leaks(rec, released, pair_idx, known_pairs, groups)
    if config.mode == "original":
        assigned, repairs = _assign_original(kept, groups, released, config.leak_policy, len(rec))
    else:
        assigned, repairs = _assign_resplit(kept, groups, inp, config), []
    output_leaks = find_leaks(rec, assigned, pair_idx, known_pairs, groups)
    found = {k: v["count"] for k, v in output_leaks.items()}
    if any(found.values()):  # pragma: no cover - a bug, not a user error
        raise RuntimeError(f"splits: the toolkit's own split leaks {found}")

    tables = _split_tables(inp, kept, assigned, groups)
    notices += [f"split {s} is empty" for s in SPLITS if not len(tables[s])]
    dropped = [int(i) for i in kept if assigned[i] is None]
    leakage = {
        "mode": config.mode,
        "config": config.to_dict(),
        "certified": not any(found.values()),
        "records": {"kept_in_manifest": len(kept), "in_splits": len(kept) - len(dropped),
                    "moved_for_leakage": sum(1 for i in kept if assigned[i] is not None
                                             and assigned[i] != released[i]
                                             and config.mode == "original"),
                    "dropped_for_leakage": len(dropped)},
        "groups": len({groups[i] for i in kept}),
        "input": input_leaks,
        "output": output_leaks,
        "repairs": capped(repairs),
        "dropped": capped(sorted(
            ({"split": released_all[i], "file_name": files[i], "group_id": groups[i]}
             for i in dropped),
            key=lambda d: (d["file_name"], d["split"]))),
        "duplicates_file": DUPLICATES_FILE if inp.duplicates_path is not None else None,
        "notices": notices,
    }
    dist = label_distribution(assigned, inp.actions, inp.reasons, label_map)
    dist["config"] = config.to_dict()
    dist["label_map"] = label_map.source
    return SplitResult(config=config, tables=tables, leakage=leakage, distribution=dist,
                       notices=notices)


def _assign_original(kept: np.ndarray, groups: np.ndarray, released: list[str | None],
                     policy: str, n: int) -> tuple[list[str | None], list[dict[str, Any]]]:
    """``original`` mode: the released split of every kept row, leaks repaired by ``policy``
    (:func:`resolve_original`); None for rows in no split."""
    assigned: list[str | None] = [None] * n
    new, repairs = resolve_original([groups[i] for i in kept], [released[i] for i in kept],
                                    policy)
    for i, s in zip(kept, new, strict=True):
        assigned[i] = s
    return assigned, repairs


def _assign_resplit(kept: np.ndarray, groups: np.ndarray, inp: SplitInput,
                    config: SplitConfig) -> list[str | None]:
    """``resplit`` mode: whole groups assigned anew by stratification; None for rows in no split."""
    assigned: list[str | None] = [None] * len(inp.records)
    gids = sorted({groups[i] for i in kept})
    gpos = {g: k for k, g in enumerate(gids)}
    member_group = np.array([gpos[groups[i]] for i in kept], dtype=np.int64)
    targets = stratification_matrix(inp.actions[kept], inp.reasons[kept])  # (n_kept, 37)
    counts = np.zeros((len(gids), targets.shape[1]), dtype=np.int64)
    np.add.at(counts, member_group, targets)
    sizes = np.bincount(member_group, minlength=len(gids))
    choice = iterative_stratification(counts, sizes, config.ratios, config.seed)
    choice, _ = refine_assignment(counts, sizes, choice, config.ratios)
    for i, g in zip(kept, member_group, strict=True):
        assigned[i] = SPLITS[int(choice[g])]
    return assigned


def _split_tables(inp: SplitInput, kept: np.ndarray, assigned: list[str | None],
                  groups: np.ndarray) -> dict[str, pd.DataFrame]:
    """One table per split (columns :data:`SPLIT_COLUMNS`), rows sorted by file name."""
    rec = inp.records
    files, released = rec["file_name"].tolist(), rec["split"].tolist()
    vids, dup, sha = rec["source_video_id"].tolist(), rec["dup_group"].tolist(), rec["sha256"].tolist()
    width, height = rec["width"].tolist(), rec["height"].tolist()
    tables = {}
    for s in SPLITS:
        idx = sorted((int(i) for i in kept if assigned[i] == s),
                     key=lambda i: (files[i], released[i]))
        tables[s] = pd.DataFrame({
            "split": pd.Series([s] * len(idx), dtype=object),
            "file_name": pd.Series([files[i] for i in idx], dtype=object),
            "image_path": pd.Series([image_path(inp.root, inp.images_dir, files[i])
                                     for i in idx], dtype=object),
            "source_video_id": pd.Series([vids[i] for i in idx], dtype=object),
            "dup_group": pd.array([dup[i] for i in idx], dtype="Int64"),
            "group_id": pd.Series([groups[i] for i in idx], dtype=object),
            "original_split": pd.Series([released[i] for i in idx], dtype=object),
            "actions": pd.Series([inp.actions[i].tolist() for i in idx], dtype=object),
            "reasons": pd.Series([inp.reasons[i].tolist() for i in idx], dtype=object),
            "sha256": pd.Series([sha[i] for i in idx], dtype=object),
            "width": pd.array([width[i] for i in idx], dtype="Int32"),
            "height": pd.array([height[i] for i in idx], dtype="Int32"),
            "weight": np.ones(len(idx), dtype=np.float32),
        })
    return tables


def output_paths(out_dir: str | Path) -> list[Path]:
    """The files ``bddoia splits`` writes, in the order it writes them."""
    d = Path(out_dir) / SPLITS_DIR
    return [d / f"{s}.parquet" for s in SPLITS] + [d / LEAKAGE_FILE, d / DISTRIBUTION_FILE]


def write_outputs(out_dir: str | Path, inp: SplitInput, result: SplitResult,
                  force: bool = False) -> list[Path]:
    """Write the split tables and JSON documents atomically; refuse to clobber without force.

    Raises:
        OutputExistsError: an output exists and ``force`` is false (nothing is written).
    """

    paths = output_paths(out_dir)
    for p in paths:
        ensure_writable(p, force)
    config = {"root": inp.root, "images_dir": inp.images_dir, **result.config.to_dict()}
    meta = provenance(COMMAND, config, inp.input_hash)
    sdir, names = paths[0].parent, [p.name for p in paths]
    begin_outputs(sdir, COMMAND, names)  # complete only when commit_outputs has run
    for s, p in zip(SPLITS, paths, strict=False):
        write_parquet(p, result.tables[s], meta=meta, schema=SPLIT_SCHEMA)
    write_json_atomic(paths[3], {**result.leakage, "input_hash": inp.input_hash})
    write_json_atomic(paths[4], {**result.distribution, "input_hash": inp.input_hash})
    commit_outputs(sdir, COMMAND, names)
    result.written = paths
    return paths


def run_splits(
    out_dir: str | Path, config: SplitConfig = SplitConfig(), *, force: bool = False,
    label_map: LabelMap = DEFAULT_LABEL_MAP,
) -> SplitResult:
    """Read ``OUT/manifest.parquet``, split, and write ``OUT/splits/`` (the library entry point).

    Raises:
        ManifestError: the manifest is missing, empty, without kept records or malformed.
        OutputExistsError: outputs exist and ``force`` is false.
        LockError: another run (e.g. ``bddoia clean``) is writing into ``OUT``.
    """

    out_dir = Path(out_dir)
    if not (out_dir / MANIFEST_FILE).is_file():  # before the lock, which creates OUT
        raise ManifestError(f"{out_dir / MANIFEST_FILE}: manifest not found; "
                            f"{_fix_clean(out_dir)}")
    # OUT/splits is the command's own folder: a link leading out of OUT is refused, not followed
    sdir = contained(out_dir, SPLITS_DIR, source=out_dir, follow=True,
                     hint=f"remove the link {out_dir / SPLITS_DIR} or choose another OUT")
    if sdir.exists() and not sdir.is_dir():
        raise OutputExistsError(f"{sdir} exists and is not a folder; move it or choose another OUT")
    # a splits folder of files bddoia did not write needs --force (they are left alone)
    check_out(sdir, command=COMMAND, force=force, elsewhere="move them out of that folder")
    for p in output_paths(out_dir):  # fail before the work, not after it
        ensure_writable(p, force)
    with output_lock(out_dir, COMMAND):  # `clean` holds the same lock while it writes OUT
        sweep_stale_temps(sdir)  # temps of a run killed before it could rename them
        inp = load_inputs(out_dir)
        result = make_splits(inp, config, label_map)
        write_outputs(out_dir, inp, result, force=force)
    return result


def read_split_table(splits_dir: str | Path, split: str) -> pd.DataFrame:
    """Read ``<splits_dir>/<split>.parquet`` written by ``bddoia splits``, checking columns.

    Raises:
        ManifestError: missing file or columns, with what to run.
    """
    if split not in SPLITS:
        raise ManifestError(f"unknown split {split!r}; splits are {', '.join(SPLITS)}")
    p = Path(splits_dir) / f"{split}.parquet"
    if not p.is_file():
        raise ManifestError(f"{p}: split table not found; run `bddoia splits OUT` first")
    return read_table(p, what="split table", columns=SPLIT_COLUMNS)


__all__ = [
    "ACTION_COMBOS",
    "DEFAULT_RATIOS",
    "DISTRIBUTION_FILE",
    "DUPLICATES_FILE",
    "LABEL_CODES",
    "LEAKAGE_FILE",
    "LEAK_POLICIES",
    "LIST_CAP",
    "MANIFEST_FILE",
    "MODES",
    "SPLITS_DIR",
    "SPLIT_COLUMNS",
    "SPLIT_SCHEMA",
    "SplitConfig",
    "SplitInput",
    "SplitResult",
    "assign_groups",
    "find_leaks",
    "image_path",
    "iterative_stratification",
    "label_distribution",
    "load_inputs",
    "make_splits",
    "pair_indices",
    "parse_ratios",
    "read_split_table",
    "refine_assignment",
    "resolve_original",
    "run_splits",
    "stratification_matrix",
    "validate_ratios",
    "write_outputs",
]
