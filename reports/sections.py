"""The sections of the HTML report, in page order: each is one function
``(inputs, page, config) -> Section | list[Section]`` and one line of :data:`SECTIONS`."""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from bddoia_tools.audit_parts import estimated_label_errors
from bddoia_tools.errors import ConfigError
from bddoia_tools.labels import (
    GROUP_ACTION,
    GROUPS,
    N_ACTIONS,
    LabelMap,
)
from bddoia_tools.pipelines.metrics import auroc
from bddoia_tools.reports import figures
from bddoia_tools.reports.page import (
    Html,
    Page,
    Section,
    absent,
    card,
    esc,
    fmt,
    html_table,
    label_chips,
    labels_html,
)
from bddoia_tools.reports.report_inputs import (
    ACTION_TABLE,
    HEAD,
    REASON_TABLE,
    ReportConfig,
    ReportInputs,
    audit_metrics,
    issue_counts,
    label_counts,
    label_index,
    num,
    ordered_splits,
    positive_codes,
    split_before_after,
)
from bddoia_tools.schema import (
    DROPPING_ISSUES,
)


def section_label_errors(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    """How many labels the audit thinks are wrong, per split, and what to review first."""
    title = "How many labels are wrong"
    img = inp.audit.get("image_scores")
    est = estimated_label_errors(inp.audit_dir) if inp.audit_dir is not None else {}
    if img is None or img.empty or not est or "review_score" not in img.columns:
        why = "no audit with a fused review score: pass AUDIT (the `bddoia audit` OUT)"
        return Section("label_errors", title, absent(why), why)
    rows = {}
    for split in ordered_splits(img["split"].unique()):
        sub = img[img["split"] == split]
        n = est.get(split)
        rows[split] = {"images": len(sub), "estimated with a wrong label": n,
                       "share": n / len(sub) if n is not None and len(sub) else np.nan,
                       "flagged likely_mislabeled": int(sub["confident_disagreement"].sum())}
    top = img.sort_values("review_score", ascending=False).head(10)
    top = top[["split", "file_name", "review_score", "evidence"]].reset_index(drop=True)
    top.index = top.index + 1
    body = ("<p>The estimate is the expected count under the fused review score (the model's "
            "label quality, the neighbours' labels, learned-rule violations, duplicate conflicts "
            "and the training run's dynamics; docs/AUDIT.md). Review first:</p>"
            + html_table(pd.DataFrame(rows).T, index_name="split")
            + html_table(top, index_name="#"))
    return Section("label_errors", title, body)


def section_cleaning(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    if inp.manifest is None:
        why = ("no clean output: pass --clean-dir (the `bddoia clean` OUT) or audit a model "
               "whose splits come from one")
        return Section("cleaning", "Cleaning", absent(why), why)
    m = inp.manifest
    parts = [f"<p>Manifest <code>{esc(inp.clean_dir)}/manifest.parquet</code>: {len(m)} records, "
             f"{int(m['keep'].fillna(False).astype(bool).sum())} kept.</p>"]
    parts.append("<h3>Records before → after cleaning, per split</h3>")
    parts.append(html_table(split_before_after(m), index_name="split"))
    counts = issue_counts(m)
    parts.append("<h3>Records per issue code</h3>")
    if counts.empty:
        parts.append("<p>No issues found.</p>")
    else:
        counts.insert(0, "drops record", ["yes" if c in DROPPING_ISSUES else "no"
                                          for c in counts.index])
        parts.append(html_table(counts, index_name="issue code"))
    parts.append(_duplicate_groups(inp, page, cfg))
    parts.append(_label_conflicts(inp, cfg))
    return Section("cleaning", "Cleaning", "\n".join(parts))


def _duplicate_groups(inp: ReportInputs, page: Page, cfg: ReportConfig) -> str:
    m = inp.manifest
    assert m is not None  # checked by the caller
    out = ["<h3>Duplicate groups</h3>"]
    if inp.duplicates is not None and len(inp.duplicates) and "kind" in inp.duplicates.columns:
        kinds = inp.duplicates.groupby("kind").size().rename("pairs").to_frame()
        out.append(html_table(kinds, index_name="pair kind"))
    if "dup_group" not in m.columns or m["dup_group"].isna().all():
        out.append("<p>No duplicate groups.</p>")
        return "\n".join(out)
    g = m[m["dup_group"].notna()]
    order = duplicate_group_order(g)
    out.append(f"<p>{len(order)} groups with {len(g)} records; "
               f"{min(len(order), cfg.max_duplicate_groups)} are shown (label conflicts first, "
               "then groups spanning splits, then the largest), the kept record first.</p>")
    images = inp.images_dir()
    lm = inp.label_map
    out.append('<div class="groups">')
    for gid in order[: cfg.max_duplicate_groups]:
        members = g[g["dup_group"] == gid].sort_values(["keep", "split", "file_name"],
                                                       ascending=[False, True, True])
        cards = []
        for _, r in members.iterrows():
            src = images / str(r["file_name"]) if images is not None else None
            thumb = page.thumbnail(
                src, f"dup_{int(gid)}_{r['split']}_{Path(str(r['file_name'])).stem}.jpg",
                width=min(cfg.thumb_width, 200))
            issues = ", ".join(str(i) for i in (r["issues"] if r["issues"] is not None else []))
            labels = labels_html(positive_codes(r.get("actions"), 0, lm)
                                 + positive_codes(r.get("reasons"), N_ACTIONS, lm), lm)
            cards.append(card(thumb, [f"{r['split']}/{r['file_name']}",
                                       "kept" if bool(r["keep"]) else "dropped",
                                       issues or "no issues", Html(f"labels: {labels}")],
                               "kept" if bool(r["keep"]) else "dropped"))
        out.append(f'<div class="group"><div class="gtitle">group {int(gid)} '
                   f"({len(members)} images)</div><div class=\"row\">{''.join(cards)}</div></div>")
    out.append("</div>")
    return "\n".join(out)


def duplicate_group_order(members: pd.DataFrame) -> list[int]:
    """Duplicate group ids, most telling first: groups with a label conflict, then groups that
    span splits, then by size (descending), then by id."""
    def has(code: str) -> pd.Series:
        return members["issues"].apply(lambda v: v is not None and code in list(v))

    by = members.assign(_c=has("label_conflict"), _x=members.groupby("dup_group")["split"]
                        .transform("nunique") > 1).groupby("dup_group")
    keys = {int(k): (not bool(g["_c"].any()), not bool(g["_x"].any()), -len(g), int(k))
            for k, g in by}
    return sorted(keys, key=keys.__getitem__)


def _label_conflicts(inp: ReportInputs, cfg: ReportConfig) -> str:
    m = inp.manifest
    assert m is not None
    rows = m[m["issues"].apply(lambda v: v is not None and "label_conflict" in list(v))]
    out = ["<h3>Label conflicts</h3>"]
    if rows.empty:
        out.append("<p>No duplicate group disagrees on its labels.</p>")
        return "\n".join(out)
    lm = inp.label_map
    recs = []
    for _, r in rows.sort_values(["dup_group", "split", "file_name"]).head(cfg.max_conflicts).iterrows():
        recs.append({
            "group": "" if pd.isna(r.get("dup_group")) else int(r["dup_group"]),
            "split": r["split"], "file": r["file_name"],
            "kept": "yes" if bool(r["keep"]) else "no",
            "actions": " ".join(positive_codes(r.get("actions"), 0, lm)),
            "explanations": " ".join(positive_codes(r.get("reasons"), N_ACTIONS, lm)),
        })
    out.append(f"<p>{len(rows)} records in groups whose members disagree"
               + (f" (first {cfg.max_conflicts} listed)" if len(rows) > cfg.max_conflicts else "")
               + ".</p>")
    table = html_table(pd.DataFrame(recs), index=False, label_map=lm,
                       label_cols=("actions", "explanations"))
    out.append(table if len(recs) <= 10 else
               f"<details><summary>The {len(recs)} records</summary>{table}</details>")
    return "\n".join(out)


def section_labels(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    tables = inp.splits
    source = "split tables"
    if not tables and inp.manifest is not None and "actions" in inp.manifest.columns:
        kept = inp.manifest[inp.manifest["keep"].fillna(False).astype(bool)]
        tables = {s: kept[kept["split"] == s] for s in ordered_splits(kept["split"].unique())}
        source = "kept manifest records"
    if not tables:
        why = "no split tables or manifest: pass --splits-dir or --clean-dir"
        return Section("labels", "Label distributions", absent(why), why)
    counts, sizes = label_counts(tables, inp.label_map)
    if counts.empty:
        why = "the split tables have no actions/reasons columns"
        return Section("labels", "Label distributions", absent(why), why)
    frac = counts / pd.Series(sizes).replace(0, np.nan)
    png = figures.label_distribution_chart(frac.fillna(0.0), page.fig_path("label_distribution.png"),
                                     tick_labels=inp.label_map.names)
    tab = counts.copy()
    sizes_txt = ", ".join(f"{s} {n}" for s, n in sizes.items())
    body = (f"<p>From the {source}: {sizes_txt} images.</p>"
            + page.img(png, "label distribution per split", "fig")
            + "<details><summary>Counts per label</summary>"
            + html_table(tab, index_name="label", label_map=inp.label_map) + "</details>")
    return Section("labels", "Label distributions", body)


def section_training(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    curves = {r.name: r.metrics for r in inp.runs if r.metrics is not None and len(r.metrics)}
    if not curves:
        why = "no run folder with metrics.parquet: pass --run"
        return Section("training", "Training curves", absent(why), why)
    png = figures.training_curves(curves, page.fig_path("training_curves.png"))
    rows = []
    for name, df in curves.items():
        rows.append({"run": name, "epochs": len(df),
                     "folder": str(next(r.path for r in inp.runs if r.name == name))})
    body = page.img(png, "training curves", "fig") + html_table(pd.DataFrame(rows), index=False)
    return Section("training", "Training curves", body)


def metrics_rows(inp: ReportInputs) -> dict[str, dict[str, float]]:
    """Rows of the paper tables: ``"<run> (<split>)"`` -> metrics, from evaluation files, and
    for the audited model ``"<run> (<split>, audit)"`` computed from ``label_scores`` for the
    splits it has no evaluation of."""
    rows: dict[str, dict[str, float]] = {}
    for r in inp.runs:
        for split in ordered_splits(r.evaluation):
            rows[f"{r.name} ({split})"] = r.evaluation[split]
    if "label_scores" in inp.audit:
        audited = inp.audited_run or "audited model"
        evaluated = next((r.evaluation for r in inp.runs if r.name == inp.audited_run), {})
        for split, vals in audit_metrics(inp.audit["label_scores"], inp.label_map).items():
            if split in evaluated:  # `bddoia evaluate` already gave this run's row
                continue
            rows.setdefault(f"{audited} ({split}, audit)", vals)
    return rows


def section_metrics(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    rows = metrics_rows(inp)
    if not rows:
        why = "no evaluation results and no audit label_scores: run `bddoia evaluate` or pass AUDIT"
        return Section("metrics", "Metrics (paper tables)", absent(why), why)

    def table(cols: Sequence[str]) -> str:
        df = pd.DataFrame({name: {c: vals.get(c, float("nan")) for c in cols}
                           for name, vals in rows.items()}).T
        df.columns = [HEAD.get(c, c.replace("action_", "").replace("reason_", "")) for c in cols]
        return html_table(df, index_name="run (split)", classes="metrics")

    per_label = pd.DataFrame({name: {c: vals.get(f"F1_{c}", float("nan"))
                                     for c in inp.label_map.codes} for name, vals in rows.items()})
    body = ("<p>Threshold 0.5; F1 per label as scikit-learn computes it, mF1 their mean, F1all "
            "sample-averaged over all images (empty ground truth scores 0; <em>F1all_nonempty"
            "</em> leaves those images out). Definitions: <code>pipelines/metrics.py</code>.</p>"
            "<h3>Actions</h3>" + table(ACTION_TABLE)
            + "<h3>Explanations and uncertainty</h3>" + table(REASON_TABLE)
            + "<details><summary>F1 per label</summary>"
            + html_table(per_label, index_name="label", label_map=inp.label_map)
            + "</details>")
    return Section("metrics", "Metrics (paper tables)", body)


def _eval_split(ls: pd.DataFrame, cfg: ReportConfig) -> str:
    present = ordered_splits(ls["split"].unique())
    if cfg.eval_split is not None:
        if cfg.eval_split not in present:
            raise ConfigError(f"eval split {cfg.eval_split!r} is not in the audit "
                              f"(it has {', '.join(present)})")
        return cfg.eval_split
    return "test" if "test" in present else present[-1]


def _groups_of(ls: pd.DataFrame, lm: LabelMap) -> pd.Series:
    if "label_group" in ls.columns and ls["label_group"].notna().all():
        return ls["label_group"].astype(str)
    groups = np.array((*lm.groups, "?"), dtype=object)
    return pd.Series(groups[label_index(ls["label"], lm)], index=ls.index)


def section_uncertainty(inp: ReportInputs, page: Page, cfg: ReportConfig) -> list[Section]:
    ls = inp.audit.get("label_scores")
    titles = {"calibration": "Reliability and ECE per label group",
              "histograms": "Uncertainty per split (u and H)",
              "risk": "Risk–coverage and AUROC of u for errors"}
    if ls is None or ls.empty:
        why = "no audit label_scores: pass AUDIT (the `bddoia audit` OUT)"
        return [Section(k, t, absent(why), why) for k, t in titles.items()]
    lm = inp.label_map
    split = _eval_split(ls, cfg)
    sub = ls[ls["split"] == split]
    grp = _groups_of(sub, lm)
    groups = {g: (sub.loc[grp == g, "y"].to_numpy(), sub.loc[grp == g, "p"].to_numpy())
              for g in GROUPS if (grp == g).any()}
    png, eces = figures.reliability_diagrams(groups, page.fig_path("reliability.png"))
    ece_tab = pd.DataFrame({"entries": {g: len(v[0]) for g, v in groups.items()},
                            "ECE": eces})
    cal = (f"<p>Split <b>{esc(split)}</b>; confidence max(p, 1−p) in 10 bins.</p>"
           + page.img(png, "reliability diagrams", "fig") + html_table(ece_tab, index_name="group"))
    sections = [Section("calibration", titles["calibration"], cal)]

    has_u = "u" in ls.columns and ls["u"].notna().any()
    values = {s: {"u": ls.loc[ls["split"] == s, "u"].to_numpy(dtype=float) if has_u else
                  np.array([]),
                  "entropy": ls.loc[ls["split"] == s, "entropy"].to_numpy(dtype=float)
                  if "entropy" in ls.columns else np.array([])}
              for s in ordered_splits(ls["split"].unique())}
    hpng = figures.uncertainty_histograms(values, page.fig_path("uncertainty_hist.png"))
    stats = pd.DataFrame({s: {"mean u": np.nanmean(v["u"]) if v["u"].size else np.nan,
                              "mean H": np.nanmean(v["entropy"]) if v["entropy"].size else np.nan}
                          for s, v in values.items()}).T
    sections.append(Section("histograms", titles["histograms"],
                             page.img(hpng, "u and H histograms", "fig")
                             + html_table(stats, index_name="split")))

    if not has_u:
        why = "the audited model has no evidential u (BCE head)"
        sections.append(Section("risk", titles["risk"], absent(why), why))
        return sections
    errors = (ls["p"].to_numpy(dtype=float) > 0.5) != (ls["y"].to_numpy() == 1)
    u = ls["u"].to_numpy(dtype=float)
    is_action = (_groups_of(ls, lm) == GROUP_ACTION).to_numpy()
    curves, auc_rows = {}, {}
    for s in ordered_splits(ls["split"].unique()):
        ms = (ls["split"] == s).to_numpy()
        curves[s] = (errors[ms], u[ms])
        auc_rows[s] = {"actions": auroc(errors[ms & is_action], u[ms & is_action]),
                       "explanations": auroc(errors[ms & ~is_action], u[ms & ~is_action]),
                       "all": auroc(errors[ms], u[ms]),
                       "error rate": float(errors[ms].mean()) if ms.any() else np.nan}
    rpng, aurc = figures.risk_coverage_curves(
        curves, page.fig_path("risk_coverage.png"),
        title="Risk–coverage of u per split" + (f" ({inp.audited_run})" if inp.audited_run else ""))
    ms = (ls["split"] == split).to_numpy()
    roc = {f"{name} ({auroc(errors[m], u[m]):.3f})": (errors[m], u[m])
           for name, m in (("actions", ms & is_action), ("explanations", ms & ~is_action),
                           ("all", ms))}
    opng = figures.error_roc_curves(roc, page.fig_path("error_roc.png"),
                                    title=f"ROC of u for errors ({split})")
    auc = pd.DataFrame(auc_rows).T
    auc["AURC"] = pd.Series(aurc)
    body = ('<div class="row">' + page.img(rpng, "risk coverage", "fig half")
            + page.img(opng, f"ROC of u for errors ({split})", "fig half") + "</div>"
            + "<p>AUROC of u for telling wrong (image, label) predictions from right ones; "
              "AURC = mean risk over all coverages (lower is better). Audited model"
            + (f" ({esc(inp.audited_run)})" if inp.audited_run else "") + ".</p>"
            + html_table(auc, index_name="split") + _runs_risk(inp, page, split))
    sections.append(Section("risk", titles["risk"], body))
    return sections


def _runs_risk(inp: ReportInputs, page: Page, split: str) -> str:
    """Risk–coverage of each run's saved predictions on ``split`` (phase 1 vs phase 2)."""
    curves, rows = {}, {}
    for r in inp.runs:
        pr = r.predictions.get(split)
        if pr is None or "u" not in pr.columns or pr["u"].isna().all() or not len(pr):
            continue
        y = np.array([list(v) for v in pr["y"]], dtype=np.int8)
        p = np.array([list(v) for v in pr["p"]], dtype=float)
        u = np.array([list(v) for v in pr["u"]], dtype=float)
        err = (p > 0.5) != (y == 1)  # (N, 25)
        curves[r.name] = (err, u)
        rows[r.name] = {"actions": auroc(err[:, :N_ACTIONS], u[:, :N_ACTIONS]),
                        "explanations": auroc(err[:, N_ACTIONS:], u[:, N_ACTIONS:]),
                        "all": auroc(err, u), "error rate": float(err.mean())}
    if not curves:
        return ""
    png, aurc = figures.risk_coverage_curves(
        curves, page.fig_path(f"risk_coverage_runs_{split}.png"),
        title=f"Risk–coverage of u per run ({split})")
    tab = pd.DataFrame(rows).T
    tab["AURC"] = pd.Series(aurc)
    return (f"<h3>Per run, from the saved predictions on {esc(split)}</h3>"
            + page.img(png, f"risk coverage per run ({split})", "fig half")
            + html_table(tab, index_name="run"))


def section_gallery(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    title = "Most ambiguous images"
    amb = inp.audit.get("ambiguity")
    ls = inp.audit.get("label_scores")
    source = "audit ambiguity ranking"
    if amb is None or amb.empty:
        ims = inp.audit.get("image_scores")
        if ims is None or ims.empty:
            why = "no audit ambiguity or image_scores table: pass AUDIT"
            return Section("gallery", title, absent(why), why)
        col = next((c for c in ("h_score", "entropy_mean", "entropy_mean_all")
                    if c in ims.columns), None)
        col = col or next((c for c in ims.columns if "entropy" in c), None)
        if col is None:
            why = "image_scores has no entropy column to rank by"
            return Section("gallery", title, absent(why), why)
        amb = ims.sort_values(col, ascending=False, kind="stable").assign(
            kind="inherently_ambiguous", score=ims[col])
        source = f"image_scores ranked by {col}"
    if "rank" in amb.columns:
        amb = amb.sort_values("rank", kind="stable")
    elif "score" in amb.columns:
        amb = amb.sort_values("score", ascending=False, kind="stable")
    # one card per image (an image can be ranked under several kinds): its best rank
    amb = amb.drop_duplicates(["split", "file_name"], keep="first").head(cfg.gallery_size)
    images = inp.images_dir()
    lm = inp.label_map
    cards = []
    for _, r in amb.iterrows():
        split, fn = str(r["split"]), str(r["file_name"])
        src = images / fn if images is not None else None
        thumb = page.thumbnail(src, f"amb_{split}_{Path(fn).stem}.jpg")
        lines = [f"{split}/{fn}", f"{r.get('kind', '')}  score {fmt(num(r.get('score')))}"]
        chips = ""
        if ls is not None:
            rows = ls[(ls["split"] == split) & (ls["file_name"] == fn)]
            chips = label_chips(rows, lm)
        involved = r.get("labels")
        if involved is not None and not (isinstance(involved, float) and math.isnan(involved)):
            codes = [involved] if isinstance(involved, str) else list(involved)
            lines.append(Html("labels involved: " + labels_html(codes, lm)))
        cards.append(card(thumb, lines, extra=chips))
    body = (f"<p>Ranked by the {source}. Chips: <span class=\"chip ok\">predicted and true</span>"
            " <span class=\"chip bad\">predicted, not true</span> <span class=\"chip miss\">true,"
            " missed</span>; the number is u for that label.</p>"
            f"<div class=\"row wrap\">{''.join(cards)}</div>")
    return Section("gallery", title, body)


def section_explain(inp: ReportInputs, page: Page, cfg: ReportConfig) -> Section:
    title = "Explanations (selected objects and predictions)"
    pngs = sorted(Path(cfg.explain_dir).glob("*.png")) if cfg.explain_dir is not None else []
    if not pngs:
        why = ("no explanation figures: run `bddoia explain --checkpoint CKPT IMAGE... --out DIR` "
               "and pass --explain-dir DIR")
        return Section("explain", title, absent(why), why)
    figs = []
    for src in pngs:
        dst = page.fig_path(f"explain/{src.name}")
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        figs.append(page.img(dst, f"explanation of {src.stem}", "fig"))
    body = ("<p>Boxes: the objects the selector kept, by importance rank (red = most important "
            "→ yellow). Labels: green = predicted and true, red = predicted but not true, gray = "
            "true but missed; p and u = 2/S per label.</p>" + "".join(figs))
    return Section("explain", title, body)


def section_ablation(inp: ReportInputs, page: Page, cfg: ReportConfig) -> list[Section]:
    """`bddoia ablate`'s runs: mean ± sd over seeds of each paper metric per phase-2 variant;
    no section at all without an ablation table (most reports have none)."""
    title = "Phase-2 ablation (AG, SP, RW against a matched control)"
    t = inp.ablation
    if t is None or t.empty:
        return []
    cols = [c for c in (*ACTION_TABLE, *REASON_TABLE) if c in t.columns]
    order = list(dict.fromkeys(["phase1", *t["variant"].astype(str)]))
    rows = {}
    for var in order:
        g = t[t["variant"].astype(str) == var]
        if g.empty:
            continue
        r: dict[str, object] = {"seeds": len(g)}
        for c in cols:
            v = g[c].to_numpy(dtype=float)
            m = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            sd = float(np.nanstd(v, ddof=1)) if np.isfinite(v).sum() > 1 else float("nan")
            r[HEAD.get(c, c)] = ("—" if math.isnan(m) else f"{m:.3f}"
                                 + ("" if math.isnan(sd) else f" ± {sd:.3f}"))
        rows[var] = r
    summary = pd.DataFrame.from_dict(rows, orient="index")
    per_run = t[["variant", "seed", *cols]].sort_values(["variant", "seed"], kind="stable")
    per_run.columns = ["variant", "seed", *(HEAD.get(c, c) for c in cols)]
    n_seeds = int(t["seed"].nunique())
    body = (f"<p>From <code>{esc(inp.ablation_path)}</code>: {len(t)} runs, {n_seeds} seed(s); "
            "mean ± sd (sample sd) over seeds on the test split; every variant starts from its "
            "seed's phase-1 weights, and <em>control</em> is the same fine-tune without AG, SP "
            "or RW, so a variant's gain is measured against it, not against phase 1.</p>"
            + html_table(summary, index_name="variant")
            + "<details><summary>Every run (variant, seed)</summary>"
            + html_table(per_run, index=False) + "</details>")
    return [Section("ablation", title, body)]


#: The page's sections in order; a new section is one function above and one line here.
SECTIONS: tuple[Callable[[ReportInputs, Page, ReportConfig], Section | list[Section]], ...] = (
    section_label_errors,
    section_cleaning,
    section_labels,
    section_training,
    section_metrics,
    section_ablation,
    section_uncertainty,
    section_gallery,
    section_explain,
)
