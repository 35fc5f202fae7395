"""Datasets over a splits table and its images: labels, proposals (boxes), augmentation.

- :func:`load_split` reads ``SPLITS_DIR/{split}.parquet`` (docs/CONTRACTS.md) and finds the
  dataset root in its metadata.
- Proposals come from a boxes Parquet (``split, file_name, x1, y1, x2, y2, cls, score`` in the
  image's own pixels, e.g. synth's ``boxes.parquet``), a fixed grid, or the detector
  (pipelines/features.py); they are scaled to the model's input size and padded to
  ``max_proposals`` with a mask.
- :func:`apply_transform` is the one implementation of the augmentation transforms (brightness,
  contrast, colour, noise, hflip), used by conventional AG, phase-2 AG and the audit.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from bddoia_tools.errors import ConfigError, ManifestError
from bddoia_tools.labels import DEFAULT_LABEL_MAP, LabelMap, label_matrix
from bddoia_tools.schema import SPLITS
from bddoia_tools.tables import read_parquet_meta, read_table

#: The subset of the split-table columns (bddoia_tools.splits.SPLIT_COLUMNS) that training reads;
#: fewer than the full contract, so a table from another tool with these columns also works.
TRAIN_COLUMNS = ("split", "file_name", "image_path", "actions", "reasons", "sha256")
BOX_COLUMNS = ("split", "file_name", "x1", "y1", "x2", "y2", "score")
TRANSFORMS = ("brightness", "contrast", "colour", "noise", "hflip")
#: Conventional AG (docs/MODEL.md): each transform with probability 0.5, mild enough that a red
#: light stays red (saturation only, never a hue shift).
AG_PROBABILITY = 0.5
AG_RANGES = {
    "brightness": ("delta", -0.12, 0.12),  # added, as a fraction of 255
    "contrast": ("factor", 0.8, 1.2),  # around the mean grey level
    "colour": ("factor", 0.8, 1.2),  # saturation: blend with the grey image
    "noise": ("sigma", 0.0, 0.03),  # Gaussian, as a fraction of 255
}


# ----------------------------------------------------------------------------- split tables
@dataclass
class SplitData:
    """One split: its table (row order kept), the dataset root and the (N, 25) labels."""

    split: str
    table: pd.DataFrame
    root: Path
    path: Path
    y: np.ndarray = field(repr=False)  # (N, 25) int8

    def image_file(self, i: int) -> Path:
        return self.root / str(self.table["image_path"].iloc[i])

    @property
    def file_names(self) -> list[str]:
        return [str(f) for f in self.table["file_name"]]

    def __len__(self) -> int:
        return len(self.table)


def labels_matrix(df: pd.DataFrame, source: str = "table") -> np.ndarray:
    """``(N, 25)`` int8 from the ``actions`` (4) and ``reasons`` (21) list columns."""
    return label_matrix(df["actions"], df["reasons"], source)


def load_split(splits_dir: str | Path, split: str, rows: pd.DataFrame | None = None) -> SplitData:
    """Read ``splits_dir/{split}.parquet``; the image root is its metadata ``config.root``.

    Args:
        rows: rows of that table already in memory (e.g. one ``--shard``'s), used in their order
            instead of reading the whole table; they need the :data:`TRAIN_COLUMNS`.
    """
    if split not in SPLITS:
        raise ConfigError(f"unknown split {split!r}; choose one of {SPLITS}")
    d = Path(splits_dir)
    path = d / f"{split}.parquet"
    if rows is None:
        df = read_table(path, f"{split} split table", TRAIN_COLUMNS)
    else:
        missing = [c for c in TRAIN_COLUMNS if c not in rows.columns]
        if missing:
            raise ManifestError(f"{path}: rows of the {split} split table lack columns {missing}")
        df = rows
    meta = read_parquet_meta(path)
    root = (meta.get("config") or {}).get("root")
    root_p = Path(root) if root else d.parent
    if not root_p.is_dir():
        raise ManifestError(f"{path}: dataset root {root_p} (metadata config.root) is not a folder; "
                            "re-run `bddoia splits` where the images are")
    df = df.reset_index(drop=True)
    return SplitData(split, df, root_p, path, labels_matrix(df, str(path)))


# ----------------------------------------------------------------------------- images
def read_image(path: str | Path,
               fix: str = "re-run `bddoia clean` and `bddoia splits`") -> np.ndarray:
    """Decode an image as BGR uint8, or raise :class:`ManifestError` naming the file and
    ``fix`` (by default the fix for an image of a split, which ``clean`` has checked)."""
    p = Path(path)
    data = np.fromfile(p, dtype=np.uint8) if p.is_file() else None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None and data.size else None
    if img is None:
        why = "image missing" if data is None else "not a decodable image"
        raise ManifestError(f"{p}: {why}; {fix}")
    return img


def resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize BGR ``img`` to ``size = (W, H)`` (area interpolation when shrinking)."""
    w, h = size
    if img.shape[1] == w and img.shape[0] == h:
        return img
    interp = cv2.INTER_AREA if img.shape[1] > w else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def to_tensor_array(img_bgr: np.ndarray) -> np.ndarray:
    """BGR uint8 (H, W, 3) -> RGB float32 (3, H, W) in [0, 1]; ``(B, H, W, 3)`` ->
    ``(B, 3, H, W)`` likewise, in one pass (the same float32 values image by image)."""
    out = np.ascontiguousarray(np.moveaxis(img_bgr[..., ::-1], -1, -3), dtype=np.float32)
    out /= 255.0
    return out


# ----------------------------------------------------------------------------- transforms
def apply_transform(img_bgr: np.ndarray, transform: str, params: dict) -> np.ndarray:
    """Apply one augmentation to a BGR uint8 image; returns a new uint8 image of the same size.

    Args:
        transform: ``brightness`` (``delta``: added fraction of 255), ``contrast``
            (``factor`` around the mean grey), ``colour`` (``factor``: saturation), ``noise``
            (``sigma``: fraction of 255, ``seed``: int), or ``hflip`` (no params; the labels
            must be remapped with :meth:`LabelMap.flip_vector`, see :func:`flip_labels`).
        params: the transform's parameters (JSON-able).

    Raises:
        ConfigError: unknown transform or missing parameter.
    """
    img = np.asarray(img_bgr)
    try:
        if transform == "hflip":
            return np.ascontiguousarray(img[:, ::-1])
        x = img.astype(np.float32)
        if transform == "brightness":
            x = x + float(params["delta"]) * 255.0
        elif transform == "contrast":
            mean = float(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).mean())
            x = (x - mean) * float(params["factor"]) + mean
        elif transform == "colour":
            grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)[..., None]
            x = grey + (x - grey) * float(params["factor"])
        elif transform == "noise":
            rng = np.random.default_rng(int(params.get("seed", 0)))
            x = x + rng.normal(0.0, float(params["sigma"]) * 255.0, size=x.shape)
        else:
            raise ConfigError(f"unknown transform {transform!r}; choose one of {TRANSFORMS}")
    except KeyError as exc:
        raise ConfigError(f"transform {transform!r} needs parameter {exc.args[0]!r}") from None
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _params_problem(transform: str, params) -> str | None:
    """Why ``params`` cannot drive ``transform`` (a missing or non-numeric parameter), else None;
    checked when a table is read, so a bad row fails before training starts. The parameter each
    transform reads is the one :data:`AG_RANGES` names (hflip reads none; ``noise``'s ``seed``
    is optional)."""
    if not isinstance(params, dict):
        return f"params must be a JSON object, got {params!r}"
    if transform in AG_RANGES:
        key = AG_RANGES[transform][0]
        v = params.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            return f"needs a finite number {key!r} in params, got {json.dumps(params)}"
    seed = params.get("seed", 0)
    if transform == "noise" and (isinstance(seed, bool) or not isinstance(seed, int)):
        return f"seed must be an integer, got {json.dumps(params)}"
    return None


def flip_labels(y: np.ndarray, label_map: LabelMap = DEFAULT_LABEL_MAP) -> np.ndarray:
    """Left<->right remap of a (25,) or (N, 25) label array for a horizontally flipped image."""
    perm = np.asarray(label_map.flip_permutation())
    return np.asarray(y)[..., perm]


def scale_boxes(boxes: np.ndarray, from_size: tuple[int, int],
                to_size: tuple[int, int]) -> np.ndarray:
    """``(k, 4)`` x1, y1, x2, y2 boxes of an image of ``from_size = (W, H)`` in the pixels of
    the same image resized to ``to_size``."""
    (w0, h0), (w, h) = from_size, to_size
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    return b * np.array([w / w0, h / h0, w / w0, h / h0], np.float32)


def flip_boxes(boxes: np.ndarray, width: float) -> np.ndarray:
    """Mirror ``(n, 4)`` x1, y1, x2, y2 boxes in an image of ``width`` pixels."""
    b = np.asarray(boxes, dtype=np.float32).copy()
    if len(b):
        b[:, [0, 2]] = width - b[:, [2, 0]]
    return b


def random_ag(rng: np.random.Generator) -> list[tuple[str, dict]]:
    """Draw conventional AG: each of brightness, contrast, colour, noise with probability 0.5."""
    out = []
    for name, (param, lo, hi) in AG_RANGES.items():
        if rng.random() < AG_PROBABILITY:
            params = {param: float(rng.uniform(lo, hi))}
            if name == "noise":
                params["seed"] = int(rng.integers(2**31))
            out.append((name, params))
    return out


# ----------------------------------------------------------------------------- proposals
@dataclass(frozen=True)
class Proposals:
    """Per-image candidate boxes in the model's input pixels, padded: ``(N, P, 4)``, ``(N, P)``."""

    boxes: np.ndarray  # (N, P, 4) float32
    mask: np.ndarray  # (N, P) bool
    source: str  # what made them, part of the feature-cache key


def grid_boxes(image_size: tuple[int, int], n: int) -> np.ndarray:
    """A fixed grid of ``n`` boxes covering the image (a detector-free baseline)."""
    w, h = image_size
    cols = int(np.ceil(np.sqrt(n * w / h)))
    rows = int(np.ceil(n / cols))
    out = []
    for r in range(rows):
        for c in range(cols):
            out.append([c * w / cols, r * h / rows, (c + 1) * w / cols, (r + 1) * h / rows])
    return np.asarray(out[:n], dtype=np.float32)


def read_boxes_table(path: str | Path) -> pd.DataFrame:
    """A boxes Parquet (docs/CONTRACTS.md), checked for its columns and coordinates.

    Raises:
        ManifestError: a coordinate that is not a finite number, a box whose ``x2 < x1`` or
            ``y2 < y1``, or a score that is not a number (a missing score is allowed); the
            first such row is named. These would otherwise reach the model as NaN features.
    """
    df = read_table(path, "boxes table", BOX_COLUMNS)
    xy = df[["x1", "y1", "x2", "y2"]].apply(pd.to_numeric, errors="coerce").to_numpy(np.float64)
    bad = ~np.isfinite(xy).all(axis=1)
    why = "a coordinate that is not a finite number"
    if not bad.any():
        bad = (xy[:, 2] < xy[:, 0]) | (xy[:, 3] < xy[:, 1])
        why = "x2 < x1 or y2 < y1"
    score = pd.to_numeric(df["score"], errors="coerce")
    if not bad.any():
        bad = (score.isna() & df["score"].notna()).to_numpy()
        why = "a score that is not a number"
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        row = df.iloc[i]
        values = " ".join(f"{k}={_cell(row[k])}" for k in ("x1", "y1", "x2", "y2", "score"))
        raise ManifestError(
            f"{path}: row {i + 1} ({row['split']}/{row['file_name']}: {values}) has {why} "
            f"({int(bad.sum())} such rows); fix or drop these boxes (pixels of the image's own "
            "size, x1 <= x2, y1 <= y2)")
    df = df.copy()
    df[["x1", "y1", "x2", "y2"]] = xy.astype(np.float32)
    df["score"] = score.astype(np.float32)
    return df


def _cell(v) -> str:
    """A table cell for an error message: numbers as ``%g`` (NaN as ``nan``), others repr'd."""
    if isinstance(v, int | float | np.number) and not isinstance(v, bool):
        return f"{float(v):g}"
    return repr(v)


def proposals_from_table(data: SplitData, boxes: pd.DataFrame, image_size: tuple[int, int],
                         max_proposals: int, source: str) -> Proposals:
    """Take each image's boxes (by ``split, file_name``), best score first, scaled to
    ``image_size`` from the image's own ``width``/``height`` (decoded when they are missing).

    Vectorised over the boxes table (one stable sort, no per-image pandas work). Ties in
    ``score`` keep the table's order; a missing score sorts last.
    """
    w_in, h_in = image_size
    n = len(data)
    out = np.zeros((n, max_proposals, 4), np.float32)
    mask = np.zeros((n, max_proposals), bool)
    sub = boxes[boxes["split"].astype(str).to_numpy() == data.split]
    if not n or not len(sub) or max_proposals < 1:
        return Proposals(out, mask, source)
    codes, names = pd.factorize(sub["file_name"].astype(str).to_numpy())
    # by image, then score descending (NaN last), then table order; the first max_proposals
    order = np.lexsort((np.arange(len(sub)), -sub["score"].to_numpy(np.float64), codes))
    code_s = codes[order]
    rank = np.arange(len(order)) - np.searchsorted(code_s, np.arange(len(names)))[code_s]
    keep = rank < max_proposals
    box_code, box_rank = code_s[keep], rank[keep]
    xy = sub[["x1", "y1", "x2", "y2"]].to_numpy(np.float32)[order[keep]]
    # each kept box goes to every data row of its image (a name may occur more than once)
    row_code = pd.Index(names).get_indexer(data.file_names)  # -1: the image has no boxes
    rows = np.flatnonzero(row_code >= 0)
    rows = rows[np.argsort(row_code[rows], kind="stable")]
    first = np.searchsorted(row_code[rows], np.arange(len(names)))
    per = np.bincount(row_code[rows], minlength=len(names))[box_code]
    box = np.repeat(np.arange(len(box_code)), per)
    within = np.arange(len(box)) - np.repeat(np.cumsum(per) - per, per)
    target = rows[first[box_code[box]] + within]
    w0 = np.full(n, np.nan)
    h0 = np.full(n, np.nan)
    if {"width", "height"} <= set(data.table.columns):
        w0 = np.array(pd.to_numeric(data.table["width"], errors="coerce"), np.float64)
        h0 = np.array(pd.to_numeric(data.table["height"], errors="coerce"), np.float64)
    for i in rows[~((w0[rows] > 0) & (h0[rows] > 0))]:  # size unknown: decode the image
        h0[i], w0[i] = read_image(data.image_file(int(i))).shape[:2]
    sx, sy = (w_in / w0).astype(np.float32), (h_in / h0).astype(np.float32)
    scale = np.stack([sx, sy, sx, sy], axis=1)
    out[target, box_rank[box]] = xy[box] * scale[target]
    mask[target, box_rank[box]] = True
    return Proposals(out, mask, source)


def grid_proposals(n: int, image_size: tuple[int, int], max_proposals: int) -> Proposals:
    b = grid_boxes(image_size, max_proposals)
    return Proposals(np.broadcast_to(b, (n, *b.shape)).copy(), np.ones((n, len(b)), bool), "grid")


def boxes_source_id(path: str | Path) -> str:
    """Identity of a boxes table for cache keys: its content hash."""
    h = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return f"table:{h[:16]}"


# ----------------------------------------------------------------------------- entries
@dataclass(frozen=True)
class Entry:
    """One training/eval item: a row of the split, optionally with a fixed transform."""

    row: int
    transform: str | None = None
    params_json: str = "{}"
    weight: float = 1.0

    @property
    def params(self) -> dict:
        return json.loads(self.params_json)

    def variant(self) -> str:
        return "" if self.transform is None else f"|{self.transform}|{self.params_json}"


def base_entries(data: SplitData, weights: np.ndarray | None = None) -> list[Entry]:
    w = np.ones(len(data), np.float32) if weights is None else weights
    return [Entry(i, weight=float(w[i])) for i in range(len(data))]


def reweight_vector(data: SplitData, table: pd.DataFrame, source: str) -> np.ndarray:
    """Per-row weights of ``data`` from a reweighting table (rows not listed keep 1.0).

    Raises:
        ManifestError: a weight that is not a finite number >= 0, an image listed twice, or a
            row naming a file that is not in this split (a table from other splits would
            otherwise change nothing, silently).
    """
    missing = [c for c in ("split", "file_name", "weight") if c not in table.columns]
    if missing:
        raise ManifestError(f"{source}: reweighting table lacks columns {missing}")
    sub = table[table["split"].astype(str) == data.split]
    names = sub["file_name"].astype(str)
    weight = pd.to_numeric(sub["weight"], errors="coerce").to_numpy(np.float64)
    bad = ~np.isfinite(weight) | (weight < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ManifestError(f"{source}: {names.iloc[i]}: weight {sub['weight'].iloc[i]!r} is not "
                            f"a finite number >= 0 ({int(bad.sum())} such rows); give each image "
                            "a weight >= 0 (1 = unchanged)")
    dup = names.duplicated()
    if dup.any():
        first = names[dup].iloc[0]
        raise ManifestError(f"{source}: {first} is listed {int((names == first).sum())} times in "
                            f"the {data.split} split ({int(dup.sum())} repeated rows); give each "
                            "image one weight")
    index = {fn: i for i, fn in enumerate(data.file_names)}
    unknown = [fn for fn in names if fn not in index]
    if unknown:
        raise ManifestError(f"{source}: {unknown[0]} is not in the {data.split} split "
                            f"({len(unknown)} of {len(names)} rows); the table is from other "
                            "splits: re-run `bddoia audit` on these splits")
    w = np.ones(len(data), np.float32)
    w[[index[fn] for fn in names]] = weight
    return w


def augmentation_entries(data: SplitData, table: pd.DataFrame, source: str,
                         weights: np.ndarray | None = None) -> list[Entry]:
    """Extra entries for phase-2 AG: one per augmentation-table row of this split."""
    missing = [c for c in ("split", "file_name", "transform", "params") if c not in table.columns]
    if missing:
        raise ManifestError(f"{source}: augmentation table lacks columns {missing}")
    index = {fn: i for i, fn in enumerate(data.file_names)}
    out = []
    for r in table[table["split"].astype(str) == data.split].itertuples(index=False):
        i = index.get(str(r.file_name))
        if i is None:
            raise ManifestError(f"{source}: {r.file_name} is not in the {data.split} split")
        if r.transform not in TRANSFORMS:
            raise ManifestError(f"{source}: {r.file_name}: unknown transform {r.transform!r}")
        try:
            params = json.loads(r.params) if isinstance(r.params, str) else dict(r.params or {})
        except json.JSONDecodeError as exc:
            raise ManifestError(f"{source}: {r.file_name}: params is not JSON ({exc})") from exc
        except (TypeError, ValueError):
            params = r.params
        problem = _params_problem(str(r.transform), params)
        if problem:
            raise ManifestError(f"{source}: {r.file_name}: {r.transform} {problem}")
        w = 1.0 if weights is None else float(weights[i])
        out.append(Entry(i, str(r.transform), json.dumps(params, sort_keys=True), w))
    return out


class ImageStore:
    """Decoded, resized BGR images of a split: from an attached decoded-image cache
    (pipelines/image_cache.py, memory-mapped, shared by runs), else decoded on first use and
    kept in memory (``keep``)."""

    def __init__(self, data: SplitData, image_size: tuple[int, int], keep: bool = True):
        self.data = data
        self.size = tuple(image_size)
        self.keep = keep
        self._cache: dict[int, np.ndarray] = {}
        self._attached = None  # row -> uint8 view (pipelines.image_cache.CachedImages)

    def attach(self, images) -> None:
        """Read rows found in ``images`` (``row in images``, ``images[row]``) from there."""
        self._attached = images
        self._cache.clear()

    def decoded(self, row: int) -> bool:
        """Whether ``get(row)`` is a look-up (attached cache or kept in memory), not a decode."""
        return (self._attached is not None and row in self._attached) or row in self._cache

    def get(self, row: int) -> np.ndarray:
        if self._attached is not None and row in self._attached:
            return self._attached[row]
        img = self._cache.get(row)
        if img is None:
            img = resize(read_image(self.data.image_file(row)), self.size)
            if self.keep:
                self._cache[row] = img
        return img


def materialise(store: ImageStore, props: Proposals, entry: Entry,
                label_map: LabelMap = DEFAULT_LABEL_MAP,
                extra: Sequence[tuple[str, dict]] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (image BGR, boxes, labels) of an entry after its fixed transform and ``extra`` ones."""
    img = store.get(entry.row)
    boxes = props.boxes[entry.row]
    y = store.data.y[entry.row]
    steps = ([(entry.transform, entry.params)] if entry.transform else []) + list(extra)
    for name, params in steps:
        img = apply_transform(img, name, params)
        if name == "hflip":
            boxes = flip_boxes(boxes, store.size[0])
            boxes[~props.mask[entry.row]] = 0.0
            y = flip_labels(y, label_map)
    return img, boxes, y


# ----------------------------------------------------------------------------- batching
def epoch_order(n: int, *, seed: int, epoch: int, shuffle: bool, rank: int = 0,
                world: int = 1) -> np.ndarray:
    """This process's item order for one epoch, as ``torch.utils.data.DistributedSampler``.

    The permutation depends only on ``(seed, epoch)``; it is padded (by wrapping) to a multiple of
    ``world`` and rank ``r`` takes ``perm[r::world]``, so with ``world`` processes each global
    batch holds the same items as one process's batch.
    """
    order = np.random.default_rng([seed, epoch]).permutation(n) if shuffle else np.arange(n)
    if world > 1:
        total = -(-n // world) * world
        if total > n:
            order = np.concatenate([order, order[: total - n]])
        order = order[rank::world]
    return order


class ImageItems:
    """Items from images: the fixed transform of each entry, plus random AG when ``augment``.

    ``batch(indices)`` returns numpy arrays: ``image (B, 3, H, W)`` RGB float32 in [0, 1],
    ``boxes (B, P, 4)``, ``mask (B, P)``, ``y (B, 25)`` float32, ``weight (B,)``.
    AG is drawn from ``(seed, epoch, entry index)`` so it does not depend on batch or process.
    """

    def __init__(self, store: ImageStore, props: Proposals, entries: Sequence[Entry], *,
                 label_map: LabelMap = DEFAULT_LABEL_MAP, augment: bool = False, seed: int = 0,
                 threads: int = 1):
        self.store, self.props, self.entries = store, props, list(entries)
        self.label_map, self.augment, self.seed = label_map, augment, seed
        self.epoch = 0
        self.threads = max(1, threads)

    def __len__(self) -> int:
        return len(self.entries)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _item_bgr(self, i: int):
        entry = self.entries[i]
        extra = random_ag(np.random.default_rng([self.seed, self.epoch, i])) if self.augment else ()
        img, boxes, y = materialise(self.store, self.props, entry, self.label_map, extra)
        return img, boxes, self.props.mask[entry.row], y, entry.weight

    def item(self, i: int):
        img, *rest = self._item_bgr(i)
        return (to_tensor_array(img), *rest)

    def _needs_work(self, indices: Sequence[int]) -> bool:
        """Whether some item of the batch is decoded or transformed (work that releases the
        GIL, worth threads), rather than read from memory as it is."""
        return self.augment or any(
            self.entries[i].transform or not self.store.decoded(self.entries[i].row)
            for i in indices)

    def batch(self, indices: Sequence[int]) -> dict[str, np.ndarray]:
        if self.threads > 1 and len(indices) > 1 and self._needs_work(indices):
            with ThreadPoolExecutor(self.threads) as ex:
                items = list(ex.map(self._item_bgr, indices))
        else:
            items = [self._item_bgr(i) for i in indices]
        img, boxes, mask, y, w = zip(*items, strict=True)
        # one float conversion for the batch: the same values as item()'s, image by image
        return {"image": to_tensor_array(np.stack(img)),
                "boxes": np.stack(boxes).astype(np.float32),
                "mask": np.stack(mask), "y": np.stack(y).astype(np.float32),
                "weight": np.asarray(w, np.float32)}
