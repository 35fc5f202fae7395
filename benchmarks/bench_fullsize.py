"""The README's CPU recipe end to end on a full-size synthetic BDD-OIA, stage by stage.

Makes ``bddoia synth --n N --size 1280x720 --fast`` (N = 22,924 x ``--scale``: the released
split sizes 16,082 / 2,270 / 4,572 at ``--scale 1``), then runs, each as a user runs it (a fresh
``python -m bddoia_tools`` process, output to a pipe as under nohup or CI)::

    clean -> splits --mode original -> train --model tiny --image-size 320x184 (the README's CPU
    settings) -> evaluate (test) -> audit -> report -> export -> query

and prints one row per stage: wall time, CPU time (of its whole process tree, pool workers
included), peak RSS (the sum over its process tree, polled every 0.2 s from /proc), disk
written (bytes added under its output folder) and the longest silence (seconds between two
lines of its output, start and exit included). Then the test metrics, the clean step's recall
of every planted defect, the audit's detection of the planted label errors and ambiguous
scenes, and whether the outputs open (``bddoia query``, the report's HTML and its images).

Targets on 2 cores at ``--scale 1``: the recipe (clean through export) <= 90 min, peak RSS
<= 6 GB, no stage silent for more than 30 s. ``--profile STAGE`` runs that stage under
cProfile and prints its top functions, to say where a stage's time goes.

``--user-view`` only times ``report``, ``export`` and every canned ``query`` on a full-size
audit (22,924 images, 573,100 label rows) made from synthetic evidence, in seconds.

``--variants N`` only times the audit's augmentation search on N synthetic 1280x720 images with
the README's CPU model (random init: the time does not depend on the weights): its scorer, which
makes every grid variant from the image resized to the model's input, against the same grid
applied to the decoded 1280x720 image before the resize (:func:`full_image_variant_scores`),
alternating in one run; it prints both, their ratio and how far the two paths' u differ.
``--audit-paths`` runs the audit of a finished recipe run in ``--work`` twice in this process,
with the scorer and with :func:`full_image_variant_scores`, and prints each one's CPU time and
how far their augmentation tables differ.
``--amp-steps`` only times training steps (forward, float32 objective, backward, Adam) of that
model at batch 4, float32 against ``train --amp``'s autocast on this machine's CPU.

Linux only (/proc). Example:
    nice -n 10 python benchmarks/bench_fullsize.py --scale 0.05 --work /tmp/full05
    nice -n 10 python benchmarks/bench_fullsize.py --scale 1 --work /tmp/full --json full.json
    python benchmarks/bench_fullsize.py --user-view --work /tmp/uv
    nice -n 10 python benchmarks/bench_fullsize.py --variants 128 --work /tmp/var
    nice -n 10 python benchmarks/bench_fullsize.py --audit-paths --work /tmp/full05
    nice -n 10 python benchmarks/bench_fullsize.py --amp-steps --work /tmp/amp
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

FULL_N = 22924  # 16,082 + 2,270 + 4,572 released records
TARGETS = {"recipe_min": 90.0, "peak_rss_gb": 6.0, "silent_s": 30.0}
#: the test metrics printed (eval_test.json holds every per-label one too)
HEADLINE = ("n_images", "action_F1all", "action_mF1", "reason_F1all", "reason_mF1",
            "auroc_u_errors", "ece_action", "ece_reason")
RECIPE = ("clean", "splits", "train", "evaluate", "audit", "report", "export", "query")


# ----------------------------------------------------------------------------- measuring


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def _rss(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, IndexError, ValueError):
        return 0


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += _children(p)
    return out


def tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and all its descendants now."""
    return sum(_rss(p) for p in _tree(pid))


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds ``pid`` has used so far (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def disk_bytes(path: Path) -> int:
    """Bytes of the regular files under ``path`` (0 when it does not exist)."""
    if path.is_file():
        return path.stat().st_size
    total = 0
    for dirpath, _, files in os.walk(path):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, name)).st_size
    return total


def run_stage(name: str, args: list[str], written: Path, log, profile: bool = False,
              check: bool = True) -> dict:
    """Run ``python -m bddoia_tools ARGS`` and measure it (see the module docstring); a failed
    command ends the benchmark unless ``check`` is False (then its row has its exit code)."""
    cmd = [sys.executable, "-m", "bddoia_tools", *args]
    if profile:
        prof = written.parent / f"{name}.prof"
        cmd = [sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "bddoia_tools", *args]
    before = disk_bytes(written)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            text=True, bufsize=1)
    peak, stop = [0], threading.Event()
    cpu: dict[int, float] = {}  # last CPU seconds seen of each process of the tree

    def poll() -> None:
        while not stop.is_set():
            pids = _tree(proc.pid)
            peak[0] = max(peak[0], sum(_rss(p) for p in pids))
            for p in pids:
                cpu[p] = max(cpu.get(p, 0.0), _cpu_s(p))
            stop.wait(0.2)

    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    last, silent, lines = t0, 0.0, []
    assert proc.stdout is not None
    for line in proc.stdout:
        now = time.perf_counter()
        silent, last = max(silent, now - last), now
        lines.append(line.rstrip("\n"))
        log(f"  [{name} {now - t0:7.1f}s] {line.rstrip()}")
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    stop.set()
    poller.join()
    silent = max(silent, time.perf_counter() - last)
    row = {"stage": name, "wall_s": round(wall, 1),
           # wait4 counts only the descendants that were waited for (not the workers of a
           # forkserver pool), the poll misses each process's last 0.2 s: the larger of the two
           "cpu_s": round(max(usage.ru_utime + usage.ru_stime, sum(cpu.values())), 1),
           "peak_rss_mb": round(max(peak[0], usage.ru_maxrss * 1024) / 2**20),
           "disk_mb": round((disk_bytes(written) - before) / 2**20, 1),
           "silent_s": round(silent, 1), "rc": proc.returncode, "tail": lines[-12:]}
    if proc.returncode and check:
        raise SystemExit(f"stage {name} failed (exit {proc.returncode}):\n" + "\n".join(lines[-30:]))
    if profile:
        import pstats

        log(f"profile of {name} (top 15 by cumulative time):")
        pstats.Stats(str(prof)).sort_stats("cumulative").print_stats(15)
    return row


# ----------------------------------------------------------------------------- quality


def clean_recall(synth_root: Path, manifest: Path) -> dict[str, tuple[int, int]]:
    """Per planted issue code: (records found with that code, planted records)."""
    import pyarrow.parquet as pq

    truth = json.loads((synth_root / "truth.json").read_text())
    t = pq.read_table(manifest, columns=["split", "file_name", "issues"]).to_pylist()
    flagged: dict[tuple[str, str], set[str]] = {}
    for r in t:
        flagged.setdefault((r["split"], r["file_name"]), set()).update(r["issues"] or [])
    out: dict[str, list[int]] = {}
    for d in truth["defects"]:
        keys = [(d["split"], d["file_name"])]
        if d.get("of"):  # a pair is found when either record carries the code
            keys.append((d["of"]["split"], d["of"]["file_name"]))
        hit = any(d["code"] in flagged.get(k, ()) for k in keys)
        c = out.setdefault(d["code"], [0, 0])
        c[0] += int(hit)
        c[1] += 1
    return {k: (v[0], v[1]) for k, v in sorted(out.items())}


def audit_detection(synth_root: Path, audit: Path) -> dict:
    """Precision and recall of the audit's ambiguity table against the planted label errors
    and ambiguous scenes, on the images the audit scored."""
    import duckdb

    from bddoia_tools.pipelines.audit.schema import (
        KIND_INHERENTLY_AMBIGUOUS,
        KIND_LIKELY_MISLABELED,
    )

    truth = json.loads((synth_root / "truth.json").read_text())
    con = duckdb.connect(str(audit / "audit.duckdb"), read_only=True)
    scored = set(con.execute("SELECT DISTINCT split, file_name FROM image_scores").fetchall())
    amb = con.execute("SELECT split, file_name, kind FROM ambiguity").fetchall()
    con.close()
    noisy = {(d["split"], d["file_name"]) for d in truth["label_noise"]} & scored
    ambiguous = {(d["split"], d["file_name"]) for d in truth["ambiguous"]} & scored
    out = {"scored_images": len(scored), "planted_label_errors": len(noisy),
           "planted_ambiguous": len(ambiguous)}
    for kind, planted in ((KIND_LIKELY_MISLABELED, noisy), (KIND_INHERENTLY_AMBIGUOUS, ambiguous),
                          ("any", noisy | ambiguous)):
        flagged = {(s, f) for s, f, k in amb if kind == "any" or k == kind}
        tp = len(flagged & planted)
        out[kind] = {"flagged": len(flagged), "true": tp,
                     "precision": round(tp / len(flagged), 3) if flagged else None,
                     "recall": round(tp / len(planted), 3) if planted else None}
    return out


def outputs_open(work: Path, audit: Path, report: Path) -> dict:
    """Check the outputs open: the audit database answers, the report's page and images exist."""
    import duckdb

    con = duckdb.connect(str(audit / "audit.duckdb"), read_only=True)
    t0 = time.perf_counter()
    n_rows = con.execute("SELECT count(*) FROM label_scores").fetchone()[0]
    q_s = time.perf_counter() - t0
    con.close()
    html = (report / "index.html").read_text()
    srcs = re.findall(r'<img[^>]+src="([^"]+)"', html)
    missing = [s for s in srcs if not s.startswith("data:") and not (report / s).is_file()]
    return {"label_score_rows": int(n_rows), "count_query_s": round(q_s, 3),
            "report_html_kb": round(len(html.encode()) / 1024), "report_images": len(srcs),
            "report_images_missing": len(missing),
            "report_dir_mb": round(disk_bytes(report) / 2**20, 1)}


# ----------------------------------------------------------------------------- at full size


def user_view(work: Path, log) -> list[dict]:
    """``report``, ``export`` and ``query`` on a full-size audit (22,924 images, 573,100 label
    rows) built from synthetic evidence (``bench_audit``'s splits and Beta parameters, no
    images), each as a user runs it."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))

    from bench_audit import RELEASED, _splits_fixture, fixture_predictor

    from bddoia_tools.pipelines import audit as A

    root = work / "at_size"
    audit = root / "audit"
    if not (audit / "label_scores").is_dir():
        t0 = time.perf_counter()
        predictor = fixture_predictor(_splits_fixture(root, RELEASED))
        A.run_audit(A.AuditConfig(checkpoint=root / "none.pt", splits_dir=root / "splits",
                                  out=audit, augment=False), predictor=predictor)
        log(f"full-size audit from synthetic evidence in {time.perf_counter() - t0:.1f} s")
    rows = []
    if not (audit / "audit.duckdb").is_file():
        rows.append(run_stage("audit --rebuild-db", ["audit", "--rebuild-db", "--out", str(audit)],
                              audit, log))
    rows += [run_stage("report@22924", ["report", str(audit), "--out", str(root / "report"),
                                       "--force"], root / "report", log),
            run_stage("export@22924", ["export", str(audit), "--to", "labelstudio", "--top", "0",
                                       "--out", str(root / "review"), "--force"],
                      root / "review", log)]
    from bddoia_tools.reports.db import canned_queries

    for name in sorted(canned_queries()):
        rows.append(run_stage(f"query {name}", ["query", str(audit), name], audit, log,
                              check=False))
    return rows


# ----------------------------------------------------------------------------- variants


def full_image_variant_scores(scorer, rows: list[int], variants) -> np.ndarray:
    """What ``scorer`` (an audit ``ModelVariantScorer``) computes, with each variant made from
    the decoded original image before the model's resize (boxes in the original's pixels,
    mirrored across its width): the reference the scorer's resize-first path is timed and
    checked against. ``(len(rows), len(variants))`` u_score."""
    from bddoia_tools.pipelines import data as D
    from bddoia_tools.pipelines import predict as P

    out = np.zeros((len(rows), len(variants)))
    imgs = [D.read_image(scorer.image_paths[r]) for r in rows]
    for k, v in enumerate(variants):
        vi = [D.apply_transform(img, v.transform, dict(v.params)) for img in imgs]
        vb = [D.flip_boxes(scorer.boxes[r], img.shape[1]) if v.transform == "hflip"
              else scorer.boxes[r] for r, img in zip(rows, imgs, strict=True)]
        alpha, beta, _ = P.predict_images(scorer.model, scorer.model_config, vi, vb,
                                          device=scorer.device)
        out[:, k] = (2.0 / (alpha + beta))[:, scorer.scope_idx].mean(axis=1)
    return out


def variant_speed(work: Path, n: int, log, repeats: int = 3, batch: int = 32) -> dict:
    """Time the augmentation search's scorer against :func:`full_image_variant_scores` on ``n``
    synthetic 1280x720 images (``bddoia synth --fast``), ``repeats`` alternating passes of each
    over every image in batches of ``batch`` rows (the search's default)."""
    import pandas as pd
    import torch

    from bddoia_tools.model.config import ModelConfig
    from bddoia_tools.model.registry import create_model
    from bddoia_tools.pipelines.audit import DEFAULT_GRID
    from bddoia_tools.pipelines.audit.scorer import ModelVariantScorer

    root = work / "variants_synth"
    if not (root / "boxes.parquet").is_file():
        subprocess.run([sys.executable, "-m", "bddoia_tools", "-q", "synth", str(root), "--n",
                        str(n), "--size", "1280x720", "--fast", "--force"], check=True)
    bx = pd.read_parquet(root / "boxes.parquet")
    by_name = {f: g[["x1", "y1", "x2", "y2"]].to_numpy(np.float32)
               for f, g in bx.groupby("file_name")}
    paths = sorted((root / "data").glob("*.jpg"))[:n]
    boxes = [by_name.get(p.name, np.zeros((0, 4), np.float32)) for p in paths]
    torch.manual_seed(0)
    mcfg = ModelConfig(name="tiny", image_size=(320, 184))  # the README's CPU model
    scorer = ModelVariantScorer(create_model(mcfg).eval(), {"model": mcfg}, paths, boxes, "all")
    batches = [list(range(i, min(i + batch, len(paths)))) for i in range(0, len(paths), batch)]
    times: dict[str, list[float]] = {"resize first": [], "original": []}
    cpu: dict[str, list[float]] = {"resize first": [], "original": []}  # this process, all threads
    scores: dict[str, np.ndarray] = {}
    paths_fn = {"resize first": scorer,
                "original": lambda rows, grid: full_image_variant_scores(scorer, rows, grid)}
    with torch.no_grad():
        for _ in range(repeats):
            for name, fn in paths_fn.items():
                t0, c0 = time.perf_counter(), time.process_time()
                scores[name] = np.concatenate([fn(b, DEFAULT_GRID) for b in batches])
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
    new, old = scores["resize first"], scores["original"]
    noise = [k for k, v in enumerate(DEFAULT_GRID) if v.transform == "noise"]
    same = [k for k in range(len(DEFAULT_GRID)) if k not in noise]
    res = {"images": len(paths), "variants": len(DEFAULT_GRID), "repeats": repeats,
           "torch_threads": torch.get_num_threads(),
           "original_s": [round(t, 2) for t in times["original"]],
           "resize_first_s": [round(t, 2) for t in times["resize first"]],
           "original_cpu_s": [round(t, 2) for t in cpu["original"]],
           "resize_first_cpu_s": [round(t, 2) for t in cpu["resize first"]],
           "ratio_median": round(float(np.median(times["original"]))
                                 / float(np.median(times["resize first"])), 2),
           "cpu_ratio_median": round(float(np.median(cpu["original"]))
                                     / float(np.median(cpu["resize first"])), 2),
           "max_abs_du_same_pixels": float(np.abs(new - old)[:, same].max()),
           "max_abs_du_noise": float(np.abs(new - old)[:, noise].max()) if noise else None,
           "u_spread_median": float(np.median(old.max(axis=1) - old.min(axis=1))),
           "chosen_same": int((new.argmax(axis=1) == old.argmax(axis=1)).sum())}
    for name in times:
        med = float(np.median(times[name]))
        cmed = float(np.median(cpu[name]))
        log(f"{name:13s} wall {med:7.2f} s, CPU {cmed:7.2f} s (medians of {repeats}): "
            f"{1000 * cmed / len(paths):6.1f} ms CPU per image ({len(DEFAULT_GRID)} variants)")
    log(f"ratio (original / resize first): wall {res['ratio_median']:.2f}x, CPU "
        f"{res['cpu_ratio_median']:.2f}x; " + json.dumps(res))
    return res


def audit_paths(work: Path, log) -> dict:
    """The audit of the recipe run in ``work`` (its ``runs/p1/best.pt`` on ``out/splits``), once
    with the augmentation search's scorer and once with :func:`full_image_variant_scores`
    in its place: wall and CPU seconds of each whole audit, and how often the two chose the
    same variant (and how far their u_after differ)."""

    import pyarrow.parquet as pq

    from bddoia_tools.pipelines import audit as A
    from bddoia_tools.pipelines.audit.scorer import CheckpointModel, ModelVariantScorer

    res: dict = {}
    tables = {}
    for name in ("resize first", "original"):
        out = work / f"audit_{name.replace(' ', '_')}"
        # force: a re-run replaces this audit's own outputs, never files it did not write
        cfg = A.AuditConfig(checkpoint=work / "runs" / "p1" / "best.pt",
                            splits_dir=work / "out" / "splits", out=out, force=True)
        ckpt = CheckpointModel(cfg)

        def factory(split, df, pred, cfg=cfg, ckpt=ckpt, name=name):
            sc = ModelVariantScorer.from_checkpoint(cfg, df, pred, ckpt)
            return sc if name == "resize first" else (
                lambda rows, grid: full_image_variant_scores(sc, rows, grid))

        t0, c0 = time.perf_counter(), time.process_time()
        A.run_audit(cfg, scorer_factory=factory)
        res[name] = {"wall_s": round(time.perf_counter() - t0, 1),
                     "cpu_s": round(time.process_time() - c0, 1)}
        tables[name] = pq.read_table(out / "augmentation_candidates").to_pandas()
        log(f"audit with {name}: {json.dumps(res[name])}")
    new, old = tables["resize first"], tables["original"]
    res["searched"] = len(new)
    res["same_variant"] = int(((new["transform"] == old["transform"])
                               & (new["params"] == old["params"])).sum())
    res["max_abs_du_after"] = float(np.abs(new["u_after"] - old["u_after"]).max())
    res["cpu_ratio"] = round(res["original"]["cpu_s"] / res["resize first"]["cpu_s"], 2)
    log("audit paths: " + json.dumps(res))
    return res


def amp_speed(log, steps: int = 10, repeats: int = 3, batch: int = 4) -> dict:
    """CPU seconds per training step of the README's CPU model (``tiny`` at 320x184, 20 boxes
    per image, one torch thread), float32 against :class:`MixedPrecision` on the CPU, after 3
    warm-up steps; ``repeats`` alternating runs of ``steps`` steps each."""
    import torch

    from bddoia_tools.model.config import ModelConfig
    from bddoia_tools.model.registry import create_model
    from bddoia_tools.pipelines.precision import MixedPrecision, cpu_has_bfloat16

    torch.set_num_threads(1)
    w, h, n_box = 320, 184, 20
    g = torch.Generator().manual_seed(0)
    images = torch.rand(batch, 3, h, w, generator=g)
    xy = torch.rand(batch, n_box, 2, generator=g) * torch.tensor([w - 40.0, h - 40.0])
    boxes, mask = torch.cat([xy, xy + 30], -1), torch.ones(batch, n_box, dtype=torch.bool)
    y = torch.randint(0, 2, (batch, 25), generator=g)
    ms: dict[str, list[float]] = {"float32": [], "amp": []}
    for _ in range(repeats):
        for name in ms:
            torch.manual_seed(0)
            model = create_model(ModelConfig(name="tiny", image_size=(w, h))).train()
            opt = torch.optim.Adam(model.parameters(), lr=1e-3, fused=True)
            amp = MixedPrecision(name == "amp", "cpu")
            objective = model.head_kind.objective_type()
            for k in range(3 + steps):
                if k == 3:
                    c0 = time.process_time()
                out = amp.forward(model, boxes, mask, images)
                loss, _ = model.objective(out["raw"], y, 5, objective)
                opt.zero_grad()
                amp.backward_step(loss, opt)
            ms[name].append(1000 * (time.process_time() - c0) / steps)
    res = {"cpu_bfloat16": cpu_has_bfloat16(), "amp": MixedPrecision(True, "cpu").describe(),
           "batch": batch, "steps": steps,
           "float32_ms": [round(v, 1) for v in ms["float32"]],
           "amp_ms": [round(v, 1) for v in ms["amp"]],
           "amp_over_float32": round(float(np.median(ms["amp"]) / np.median(ms["float32"])), 2)}
    log(f"training step, batch {batch}: float32 {np.median(ms['float32']):.1f} ms CPU, --amp "
        f"({res['amp']}) {np.median(ms['amp']):.1f} ms CPU: {res['amp_over_float32']:.2f}x; "
        + json.dumps(res))
    return res


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=1.0,
                    help="fraction of the full size (22,924 images); default 1")
    ap.add_argument("--work", type=Path, required=True, help="working folder (made if missing)")
    ap.add_argument("--epochs", type=int, default=None,
                    help="train epochs (default: train's own default, as the README runs it)")
    ap.add_argument("--workers", type=int, default=0, help="synth/clean workers (0 = all)")
    ap.add_argument("--freeze-backbone", action="store_true",
                    help="train with --freeze-backbone (the tiny CNN frozen, its features "
                    "cached once: the README's faster laptop recipe)")
    ap.add_argument("--profile", choices=RECIPE, action="append", default=[],
                    help="run this stage under cProfile and print where its time goes")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--user-view", action="store_true",
                    help="only time report, export and every canned query on a full-size audit "
                    "made from synthetic evidence (no images, no training)")
    ap.add_argument("--variants", type=int, metavar="N", default=0,
                    help="only time the augmentation search's variant scoring on N synthetic "
                    "1280x720 images, resize-first against the original-size transforms")
    ap.add_argument("--audit-paths", action="store_true",
                    help="only run the audit of the recipe run in --work with the scorer and with "
                    "the original-size variants, and compare")
    ap.add_argument("--amp-steps", action="store_true",
                    help="only time training steps of the README's CPU model, float32 against "
                    "train --amp's autocast on this CPU")
    a = ap.parse_args(argv)
    if not 0 < a.scale <= 1:
        ap.error("--scale must be in (0, 1]")
    n = max(200, round(FULL_N * a.scale))
    w = a.work.resolve()
    w.mkdir(parents=True, exist_ok=True)
    root, out, run, rev = w / "synth", w / "out", w / "runs" / "p1", w / "review"
    logf = (w / "bench_fullsize.log").open("a")

    def log(msg: str) -> None:
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    if a.variants or a.amp_steps or a.audit_paths:
        res = (variant_speed(w, a.variants, log) if a.variants
               else audit_paths(w, log) if a.audit_paths else amp_speed(log))
        if a.json:
            a.json.write_text(json.dumps(res, indent=1))
        return 0
    if a.user_view:
        rows = user_view(w, log)
        log(f"\n{'command (full-size audit)':34s} {'wall s':>8s} {'CPU s':>8s} "
            f"{'peak RSS MB':>12s} {'disk MB':>9s}  exit")
        for r in rows:
            log(f"{r['stage']:34s} {r['wall_s']:8.1f} {r['cpu_s']:8.1f} {r['peak_rss_mb']:12d} "
                f"{r['disk_mb']:9.1f}  {r['rc']}" + (f"  {r['tail'][-1][:90]}" if r["rc"] else ""))
        if a.json:
            a.json.write_text(json.dumps(rows, indent=1))
        return 0

    train = ["train", str(out / "splits"), "--out", str(run), "--model", "tiny",
             "--image-size", "320x184", "--force"]
    if a.epochs:
        train += ["--epochs", str(a.epochs)]
    if a.freeze_backbone:
        train += ["--freeze-backbone"]
    stages = [
        ("clean", ["clean", str(root), "--out", str(out), "--workers", str(a.workers),
                   "--force"], out),
        ("splits", ["splits", str(out), "--mode", "original", "--force"], out / "splits"),
        ("train", train, run),
        ("evaluate", ["evaluate", "--checkpoint", str(run / "best.pt"), str(out / "splits"),
                      "--split", "test", "--force"], run),
        ("audit", ["audit", "--checkpoint", str(run / "best.pt"), str(out / "splits"), "--out",
                   str(out / "audit"), "--force"], out / "audit"),
        ("report", ["report", str(out / "audit"), "--out", str(out / "report"), "--force"],
         out / "report"),
        ("export", ["export", str(out / "audit"), "--to", "labelstudio", "--top", "0", "--out",
                    str(rev), "--force"], rev),
        ("query", ["query", str(out / "audit"), "SELECT label, count(*) AS n, avg(u) AS u "
                   "FROM label_scores GROUP BY label ORDER BY label"], out / "audit"),
    ]
    log(f"bench_fullsize: n = {n} (scale {a.scale}) at 1280x720 in {w}; "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    rows = []
    if (root / "truth.json").is_file():
        log(f"reusing {root}")
    else:
        rows.append(run_stage("synth", ["synth", str(root), "--n", str(n), "--size", "1280x720",
                                        "--fast", "--workers", str(a.workers), "--force"],
                              root, log))
    for name, args, written in stages:
        rows.append(run_stage(name, args, written, log, profile=name in a.profile))
    recipe = [r for r in rows if r["stage"] in RECIPE]
    tot_wall = sum(r["wall_s"] for r in recipe)
    tot_cpu = sum(r["cpu_s"] for r in recipe)
    log("")
    log(f"{'stage':10s} {'wall s':>8s} {'CPU s':>8s} {'peak RSS MB':>12s} {'disk MB':>9s} "
        f"{'silent s':>9s}")
    for r in rows:
        log(f"{r['stage']:10s} {r['wall_s']:8.1f} {r['cpu_s']:8.1f} {r['peak_rss_mb']:12d} "
            f"{r['disk_mb']:9.1f} {r['silent_s']:9.1f}")
    peak = max(r["peak_rss_mb"] for r in recipe)
    silent = max(recipe, key=lambda r: r["silent_s"])
    log(f"{'recipe':10s} {tot_wall:8.1f} {tot_cpu:8.1f} {peak:12d}   (clean .. query; "
        f"synth not counted)")
    ev = json.loads((run / "eval_test.json").read_text())
    result = {"n": n, "scale": a.scale, "stages": rows, "recipe_wall_s": round(tot_wall, 1),
              "recipe_cpu_s": round(tot_cpu, 1), "peak_rss_mb": peak,
              "longest_silence": [silent["stage"], silent["silent_s"]],
              "test": {k: ev[k] for k in HEADLINE if isinstance(ev.get(k), (int, float))},
              "clean_recall": clean_recall(root, out / "manifest.parquet"),
              "audit_detection": audit_detection(root, out / "audit"),
              "outputs": outputs_open(w, out / "audit", out / "report")}
    log("")
    log("test metrics: " + ", ".join(f"{k} {v:.4g}" for k, v in result["test"].items()))
    log("clean recall of planted defects: " + ", ".join(
        f"{k} {f}/{p}" for k, (f, p) in result["clean_recall"].items()))
    log("audit detection: " + json.dumps(result["audit_detection"]))
    log("outputs: " + json.dumps(result["outputs"]))
    full = 1 / a.scale
    log(f"targets at this scale: recipe {tot_wall / 60:.1f} min, peak RSS {peak / 1024:.2f} GB, "
        f"longest silence {silent['silent_s']:.1f} s ({silent['stage']}); linear in n to full "
        f"size (an extrapolation): {tot_wall * full / 60:.0f} min against "
        f"{TARGETS['recipe_min']:.0f}")
    if a.json:
        a.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
