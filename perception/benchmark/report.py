"""Render an evaluation (evaluate.Evaluation.run) as Markdown tables, a JSON summary and PNG figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.benchmark.metrics import mcnemar

METHOD_NAMES = {"raw": "Raw backbone", "linear": "Linear classifier", "protonet": "ProtoNet",
                "caliper_rendered": "CALIPER, rendered support", "caliper_real": "CALIPER, real support",
                "caliper": "CALIPER, rendered+real"}


def _pct(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def _p(p: float) -> str:
    return "<0.001" if p < 0.001 else f"{p:.3f}"


class Tables:
    """Derived numbers of an evaluation result `res` (see evaluate.py) on its ground truth."""

    def __init__(self, res: dict, y_test: np.ndarray, is_train_q: np.ndarray, classes18: list[str], n16: int) -> None:
        self.res, self.y, self.t16, self.classes, self.n16 = res, y_test, is_train_q, classes18, n16
        self.ks = res["ks"]
        self.u2 = ~is_train_q

    def acc(self, method: str, k: int, setting: str) -> float:
        """setting: "16" (16-class closed set) or "18" / "18_T16" / "18_U2" (+ "_fused" variants)."""
        v = self.res["methods"][method][k]
        fused = setting.endswith("_fused")
        base = setting.replace("_fused", "")
        if base == "16":
            a = v["16_fused" if fused else "16"]
            return float(a.mean()) if a.size else float("nan")
        a = v["18_fused" if fused else "18"]
        if not a.size:
            return float("nan")
        if base == "18_T16":
            a = a[:, self.t16]
        elif base == "18_U2":
            a = a[:, self.u2]
        return float(a.mean()) if a.size else float("nan")

    def correct(self, method: str, k: int, fused: bool, subset: str) -> np.ndarray:
        a = self.res["methods"][method][k]["18_fused" if fused else "18"][0]
        return a if subset == "Overall" else a[self.t16] if subset == "Training16" else a[self.u2]

    def mcnemar(self, other: str, k: int, subset: str) -> dict:
        return mcnemar(self.correct("caliper", k, True, subset), self.correct(other, k, False, subset))

    def probe_confusion(self, k: int, fused: bool) -> dict:
        v = self.res["methods"]["caliper"][k]["pred18_fused" if fused else "pred18"]
        out = {}
        cols = [c for c in ("screw_h", "screw_i", "screw_c") if c in self.classes]
        for p in [c for c in ("screw_h", "screw_i") if c in self.classes]:
            rows = self.y == self.classes.index(p)
            preds = v[:, rows].ravel()
            n = max(len(preds), 1)
            d = {c: float(np.sum(preds == self.classes.index(c)) / n) for c in cols}
            d["Other"] = 1.0 - sum(d.values())
            out[p] = d
        return out


def endtoend_summary(e2e: dict) -> dict:
    """The summary keys of end-to-end scores (endtoend.EndToEndResult.summary). The `_k10`
    names are the paper's support budget; `endtoend_support_k` is the budget actually used."""
    worst = e2e["per_class"][0] if e2e["per_class"] else {"class": None, "accuracy": float("nan")}
    return {"endtoend_overall_k10": e2e["overall"], "endtoend_min_class_k10": worst["accuracy"],
            "endtoend_min_class_name_k10": worst["class"], "endtoend_unseen2_k10": e2e["unseen2"]["accuracy"],
            "endtoend_localisation_recall": e2e["localisation_recall"],
            "endtoend_gt_mask_overall_k10": e2e["gt_mask_overall"], "endtoend_support_k": e2e["support_k"]}


def endtoend_markdown(e2e: dict, title: str = "End-to-end recognition") -> list[str]:
    """Markdown lines: overall end-to-end vs ground-truth-mask accuracy, localisation recall,
    Unseen2, and the per-class table worst class first."""
    u2 = e2e["unseen2"]
    k = e2e.get("support_k")
    md = [f"## {title}{f' (K={k})' if k else ''}", "",
          "The recognizer's own segmenter and measurement on every Test image; each ground-truth instance takes "
          "the recognition of largest mask IoU >= 0.5 (greedy by IoU, one recognition per instance); a missed "
          "instance counts wrong. GT mask: the same recognizer on the annotated masks of the same images.", "",
          f"End to end **{_pct(e2e['overall'])}%** vs GT mask {_pct(e2e['gt_mask_overall'])}% over "
          f"{e2e['n_instances']} instances in {e2e['n_images']} images; localisation recall "
          f"{_pct(e2e['localisation_recall'])}% ({e2e['n_matched']}/{e2e['n_instances']}); recognitions matching "
          f"no instance: {e2e['n_unmatched']} of {e2e['n_recognitions']}.  ",
          f"Unseen2 ({', '.join(u2['classes']) or 'none'}): end to end {_pct(u2['accuracy'])}% vs GT mask "
          f"{_pct(u2['gt_mask_accuracy'])}% (n = {u2['n']}, localisation {_pct(u2['localisation_recall'])}%)."]
    if e2e.get("unknown_classes"):
        md.append(f"Classes of the tier the inventory does not hold (always wrong): {', '.join(e2e['unknown_classes'])}.")
    md += ["", "| class | n | end-to-end acc % | GT-mask acc % | most common confusion |", "|---|---|---|---|---|"]
    for row in e2e["per_class"]:
        top = "-" if row["top_confusion"] is None else "{} ({}/{})".format(*row["top_confusion"], row["n"])
        md.append(f"| {row['class']} | {row['n']} | {_pct(row['accuracy'])} | {_pct(row['gt_mask_accuracy'])} | {top} |")
    return md + [""]


def build_report(res: dict, t: Tables, extra: dict, command: str, seed: int, quick: bool) -> tuple[str, dict]:
    """(Markdown text, JSON dict with `summary`) of an evaluation."""
    ks, kmax = t.ks, max(t.ks)
    det = extra["detections"]
    loc = det["n_matched"] / max(det["n_gt"], 1)
    md = [f"# CALIPER synthetic benchmark{' (quick mode)' if quick else ''}", "",
          f"Command: `{command}`  ", f"Seed: {seed}; support draws per K: {res['n_draws']}; backbone: "
          f"`{extra['backbone']}`; matched detections: {det['n_matched']} / {det['n_gt']} ground-truth instances.", ""]
    md += ["## Localisation", "", f"Greedy class-agnostic IoU >= 0.5 matching: recall **{_pct(loc)}%** "
           f"({det['n_matched']}/{det['n_gt']}); detections {det['n_det']}; false detections per empty BV2 frame: "
           f"{extra['bv2']['per_frame']:.2f}.", ""]
    if "endtoend" in res:
        md += endtoend_markdown(res["endtoend"], "End-to-end recognition (decisive size, as the inventory ships)")
    if "endtoend_paper" in res:
        md += endtoend_markdown(res["endtoend_paper"], "End-to-end recognition (the paper's fusion formula alone)")
    head = "| Method | " + " | ".join(f"K={k}" for k in ks) + " |"
    sep = "|---" * (len(ks) + 1) + "|"
    md += ["## Table 1: 16-class closed set (accuracy %, matched detections)", "", head, sep]
    for m in ("raw", "linear", "protonet", "caliper_rendered", "caliper_real", "caliper"):
        fused = m.startswith("caliper")
        md.append(f"| {METHOD_NAMES[m]} | " + " | ".join(_pct(t.acc(m, k, "16_fused" if fused else "16")) for k in ks) + " |")
    md += ["", "## Table 2: 18-class after enrollment (accuracy %)", "",
           "| Method | " + " | ".join(f"{s} K={k}" for s in ("Overall", "Training16", "Unseen2") for k in ks) + " |",
           "|---" * (3 * len(ks) + 1) + "|"]
    for m in ("raw", "linear", "protonet", "caliper"):
        f = "_fused" if m == "caliper" else ""
        cells = [_pct(t.acc(m, k, s + f)) for s in ("18", "18_T16", "18_U2") for k in ks]
        md.append(f"| {METHOD_NAMES[m] if m != 'caliper' else 'CALIPER'} | " + " | ".join(cells) + " |")
    md += ["", "## Table 3: McNemar exact test, CALIPER vs baselines (18-class, first draw)", "",
           "| Comparison | " + " | ".join(f"b, c, p K={k}" for k in ks) + " |", "|---" * (len(ks) + 1) + "|"]
    mc = {}
    for other in ("linear", "protonet"):
        for subset in ("Overall", "Training16", "Unseen2"):
            cells = []
            for k in ks:
                r = t.mcnemar(other, k, subset)
                mc[f"{other}_{subset}_k{k}"] = r
                cells.append(f"{r['b']}, {r['c']}, {_p(r['p'])}")
            md.append(f"| vs {METHOD_NAMES[other]}: {subset} | " + " | ".join(cells) + " |")
    md += ["", "## Table 4: metric-fusion ablation (CALIPER, accuracy %)", "",
           "| | " + " | ".join(f"{s} K={k}" for s in ("16-class", "18 Overall", "18 Training16", "18 Unseen2")
                               for k in ks) + " |", "|---" * (4 * len(ks) + 1) + "|"]
    rows = {}
    for label, f in (("No metric fusion", ""), ("With metric fusion", "_fused")):
        rows[label] = [t.acc("caliper", k, s + f) for s in ("16", "18", "18_T16", "18_U2") for k in ks]
        md.append(f"| {label} | " + " | ".join(_pct(x) for x in rows[label]) + " |")
    md.append("| Delta (pp) | " + " | ".join(f"{100 * (a - b):+.1f}" for a, b in
                                          zip(rows["With metric fusion"], rows["No metric fusion"])) + " |")
    fusion_mc = {}
    for k in ks:
        for subset in ("Overall", "Training16", "Unseen2"):
            fusion_mc[f"{subset}_k{k}"] = mcnemar(t.correct("caliper", k, True, subset),
                                                 t.correct("caliper", k, False, subset))
    md += ["", "Fusion McNemar (fused vs not, first draw): " + "; ".join(
        f"{s} K={k}: b={fusion_mc[f'{s}_k{k}']['b']}, c={fusion_mc[f'{s}_k{k}']['c']}, p={_p(fusion_mc[f'{s}_k{k}']['p'])}"
        for k in ks for s in ("Overall", "Training16", "Unseen2")), "",
        f"Fusion parameters calibrated on RLI12: theta = {res['fusion']['theta']:.3f}, lambda = "
        f"{res['fusion']['lambda']:.4f} (RLI12 accuracy {_pct(res['fusion']['rli_acc_appearance'])}% -> "
        f"{_pct(res['fusion']['rli_acc_fused'])}% on {res['fusion']['n_rli']} instances).", ""]
    md += [f"## Table 5: probe confusion at K={kmax} (row-normalised %)", ""]
    conf = {}
    for fused in (False, True):
        conf["fused" if fused else "no_fusion"] = t.probe_confusion(kmax, fused)
    cols = list(next(iter(conf["fused"].values())).keys()) if conf["fused"] else []
    md += ["| True class | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for tag in ("no_fusion", "fused"):
        for p, d in conf[tag].items():
            md.append(f"| {p}, {tag.replace('_', ' ')} | " + " | ".join(_pct(d[c]) for c in cols) + " |")
    cap = {k: res["methods"]["caliper"][k] for k in ks}
    md += ["", "## Interference (Proposition 1), Training16 detections", "",
           "| K | captured by a probe (appearance) | assigned to a probe after fusion | bound I(B_N) | subset violations |",
           "|---|---|---|---|---|"]
    inter = {}
    for k in ks:
        c = cap[k]
        inter[k] = {"capture_mean": float(np.mean(c["capture"])), "after_fusion_mean": float(np.mean(c["capture_fused"])),
                    "bound_mean": float(np.mean(c["bound"])), "violations": int(c["bound_violations"])}
        md.append(f"| {k} | {inter[k]['capture_mean']:.1f} | {inter[k]['after_fusion_mean']:.1f} | "
                  f"{inter[k]['bound_mean']:.1f} | {inter[k]['violations']} |")
    gap = {k: {"rendered_to_real": t.acc("raw_rendered", k, "16"), "real_to_real": t.acc("raw_real", k, "16")} for k in ks}
    md += ["", "## Domain gap (raw backbone, 16-class, Test detections)", "",
           "| K | rendered -> real | real -> real |", "|---|---|---|"]
    md += [f"| {k} | {_pct(g['rendered_to_real'])} | {_pct(g['real_to_real'])} |" for k, g in gap.items()]
    md += ["", "## Separability S(A->B) (support data only)", ""]
    for cat, d in res["separability"].items():
        md += [f"**{cat}**", "", "| A \\ B | " + " | ".join(d["classes"]) + " |", "|---" * (len(d["classes"]) + 1) + "|"]
        for a, row in zip(d["classes"], d["S"]):
            md.append(f"| {a} | " + " | ".join("-" if not np.isfinite(x) and a == b else f"{x:.1f}"
                                              for b, x in zip(d["classes"], row)) + " |")
        md.append("")
    md += ["## Onboarding", "", "| class | mask IoU vs sim ground truth | profile major x minor (mm) | n |",
           "|---|---|---|---|"]
    for c, d in res["onboarding"].items():
        p = d["profile"]
        md.append(f"| {c} | {d['mask_iou']:.3f} | {1000 * np.exp(p['mu_a']):.1f} x {1000 * np.exp(p['mu_b']):.1f} | {p['n']} |"
                  if d["mask_iou"] is not None else f"| {c} | n/a | - | {p['n']} |")
    for pname, p in res["probe_profiles"].items():
        md.append(f"| {pname} (SI10 live) | - | {1000 * np.exp(p['mu_a']):.1f} x {1000 * np.exp(p['mu_b']):.1f} | {p['n']} |")
    u2_nf = t.acc("caliper", kmax, "18_U2")
    summary = {
        "loc_recall": loc, "overall_k10": t.acc("caliper", kmax, "18_fused"),
        "training16_k10": t.acc("caliper", kmax, "18_T16_fused"), "unseen2_k10": t.acc("caliper", kmax, "18_U2_fused"),
        "unseen2_nofusion_k10": u2_nf,
        "unseen2_fusion_gain_k10_pp": 100 * (t.acc("caliper", kmax, "18_U2_fused") - u2_nf),
        "training16_fusion_mcnemar_p_k10": fusion_mc[f"Training16_k{kmax}"]["p"],
        "vs_protonet_overall_p_k10": mc[f"protonet_Overall_k{kmax}"]["p"],
        "vs_linear_overall_p_k10": mc[f"linear_Overall_k{kmax}"]["p"],
        "closed16_k10": t.acc("caliper", kmax, "16_fused"),
        "k_max": kmax, "command": command, "seed": seed, "quick": quick,
    }
    if "endtoend" in res:
        summary.update(endtoend_summary(res["endtoend"]))
    if "endtoend_paper" in res:
        paper = endtoend_summary(res["endtoend_paper"])
        summary.update({k.replace("endtoend_", "endtoend_paper_"): paper[k] for k in
                        ("endtoend_overall_k10", "endtoend_min_class_k10", "endtoend_min_class_name_k10",
                         "endtoend_unseen2_k10")})
    md += ["", "## Summary", "", "| key | value |", "|---|---|"]
    md += [f"| {k} | {v:.4f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in summary.items()]
    md += ["", f"Scale degeneracy check: Unseen2 without fusion at K={kmax} is {_pct(u2_nf)}% "
           f"({'<=' if u2_nf <= 0.6 else '>'} 60%: the simulation "
           f"{'reproduces' if u2_nf <= 0.6 else 'does NOT reproduce'} the probes' appearance ambiguity)."]
    tables = {
        "table1": {m: {k: t.acc(m, k, "16_fused" if m.startswith("caliper") else "16") for k in ks}
                   for m in ("raw", "linear", "protonet", "caliper_rendered", "caliper_real", "caliper")},
        "table2": {m: {s: {k: t.acc(m, k, s + ("_fused" if m == "caliper" else "")) for k in ks}
                       for s in ("18", "18_T16", "18_U2")} for m in ("raw", "linear", "protonet", "caliper")},
        "table3": mc, "table4": {"no_fusion": rows["No metric fusion"], "fused": rows["With metric fusion"],
                                 "fusion_mcnemar": fusion_mc},
        "table5": conf, "interference": inter, "domain_gap": gap, "separability": res["separability"],
        "fusion": res["fusion"], "onboarding": res["onboarding"], "probe_profiles": res["probe_profiles"],
        "localisation": {"recall": loc, **{k: det[k] for k in ("n_gt", "n_det", "n_matched")}, "bv2": extra["bv2"]},
    }
    for key in ("endtoend", "endtoend_paper"):
        if key in res:
            tables[key] = res[key]
    return "\n".join(md) + "\n", {"summary": summary, "tables": tables, "timing_s": extra.get("timing_s", {}),
                                  "backbone_selection": extra.get("backbone_selection")}


def figures(res: dict, t: Tables, out_dir: Path) -> list[str]:
    """Separability heat-maps, the enrollment-cost figure and probe confusion matrices (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    seps = res["separability"]
    fig, axes = plt.subplots(1, len(seps), figsize=(4.5 * len(seps), 4))
    for ax, (cat, d) in zip(np.atleast_1d(axes), seps.items()):
        S = np.array(d["S"], float)
        im = ax.imshow(np.where(np.isfinite(S), S, np.nan), cmap="viridis")
        ax.set_xticks(range(len(d["classes"])), d["classes"], rotation=60, fontsize=7)
        ax.set_yticks(range(len(d["classes"])), d["classes"], fontsize=7)
        ax.set_title(f"S(A->B): {cat}")
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(out_dir / "separability.png", dpi=110)
    plt.close(fig)
    files.append("separability.png")
    ks = t.ks
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(ks, [100 * t.acc("caliper", k, "16_fused") for k in ks], "b--o", label="Training16, 16-way")
    ax.plot(ks, [100 * t.acc("caliper", k, "18_T16_fused") for k in ks], "b-o", label="Training16, 18-way")
    ax.plot(ks, [100 * t.acc("caliper", k, "18_U2_fused") for k in ks], "r-o", label="Unseen2, 18-way")
    ax.set_xlabel("support budget K")
    ax.set_ylabel("accuracy (%)")
    ax.set_xticks(ks)
    ax.legend(fontsize=8)
    ax.set_title("Enrollment cost")
    fig.tight_layout()
    fig.savefig(out_dir / "enrollment_cost.png", dpi=110)
    plt.close(fig)
    files.append("enrollment_cost.png")
    from perception.benchmark.metrics import confusion

    kmax = max(ks)
    for fused in (False, True):
        preds = res["methods"]["caliper"][kmax]["pred18_fused" if fused else "pred18"][0]
        C = confusion(t.y, preds, len(t.classes)).astype(float)
        C = C / np.maximum(C.sum(axis=1, keepdims=True), 1)
        fig, ax = plt.subplots(figsize=(6.5, 5.5))
        im = ax.imshow(100 * C, cmap="Blues", vmin=0, vmax=100)
        ax.set_xticks(range(len(t.classes)), t.classes, rotation=75, fontsize=7)
        ax.set_yticks(range(len(t.classes)), t.classes, fontsize=7)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(f"CALIPER 18-class confusion, K={kmax}, {'fused' if fused else 'no fusion'}")
        fig.colorbar(im, ax=ax, fraction=0.046)
        fig.tight_layout()
        name = f"confusion_k{kmax}_{'fused' if fused else 'nofusion'}.png"
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)
        files.append(name)
    return files
