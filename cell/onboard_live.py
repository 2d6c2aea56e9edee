"""Building a whole inventory on the cell from nothing (`caliper-cell onboard --live`).

1. An empty inventory with the offline backbone and no head (raw L2-normalised features) takes
   each class in turn as `teach` teaches it (cell/teach.py: the arm circles the part, the
   segmenter masks every view, the operator turns it over); it only serves the teach routine's
   segmenter and separability print, and is left in the work folder.
2. Every class's captures are read back from disk (the benchmark layout teach wrote, as a real
   cell's would be) and split: every `holdout_every`-th accepted view and the home view of each
   face are held out; the rest are the class's support views.
3. The head is trained episodically (perception.head.train_head) with the paper's sim-to-real
   episodes: supports from rendered views of the part's model where one exists (the simulated
   parts: sim.tiers.views.reconstruction_views; a real part without a model: its own support
   views), queries from the captured support views; every captured view also under two other
   lamps (perception.preprocess.photometric_jitter), as the benchmark's onboarding does.
4. The inventory is written: per class a bank of its rendered views (at most `rendered_per_class`)
   and captured support views through the new head, and the live size profile of the captured
   support views (the measurement inference uses); fusion (theta, lambda) is calibrated on the
   held-out views only (perception.fusion.calibrate), never on a view a support pool came from,
   for the posterior the cell gates its sure decisions on (cell.selection), not argmax accuracy.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from cell.selection import POSTERIOR_TAU
from cell.teach import TeachParams, TeachResult
from perception import DEFAULT_BACKBONE, Embedder, Inventory, Recognizer, make_backbone
from perception.bank import SupportBank
from perception.benchmark.dataset import ImageTier
from perception.errors import InventoryError, PreprocessError
from perception.fusion import (RULE_OUT_Z_DEFAULT, FusionParams, appearance_scores, calibrate, fuse,
                               size_log_posteriors, true_class_log_posterior)
from perception.geometry import measure
from perception.head import EpisodeConfig, OnnxHead, export_head_onnx, train_head
from perception.preprocess import make_crop, photometric_jitter
from perception.size_profile import SizeProfile


@dataclass(frozen=True)
class LiveClass:
    """One class to teach: its name, coarse category and, where a part model exists, the sim part
    it is (sim/data/parts.toml; rendered views are made of it)."""

    name: str
    coarse: str
    model: str | None = None


@dataclass(frozen=True)
class LiveOnboardParams:
    """teach: the view set of every class; holdout_every: every n-th accepted view of a class is
    held out for the fusion calibration (with the home views); k: the support budget; rendered_*:
    the model views (elevations deg, azimuths, pixels) and how many of them join a bank;
    photometric_copies: extra lamps per captured view; episodes: head training; seed."""

    teach: TeachParams = TeachParams()
    holdout_every: int = 4
    k: int = 10
    rendered_elevations_deg: tuple[float, ...] = (25.0, 45.0, 65.0)
    rendered_azimuths: int = 24
    rendered_size_px: int = 160
    rendered_per_class: int = 60
    photometric_copies: int = 2
    episodes: int = 2000
    seed: int = 0


@dataclass
class _ClassViews:
    """One class's captured views read back from disk, split into support and held-out."""

    cls: LiveClass
    support: list = field(default_factory=list)       # (frame, mask)
    held_out: list = field(default_factory=list)      # (frame, mask)


# teach(cls, recognizer, captures_dir) -> TeachResult: the cell's teach routine for one class
TeachFn = Callable[[LiveClass, Recognizer, Path], TeachResult]


def read_class_views(captures: Path, cls: LiveClass, holdout_every: int) -> _ClassViews:
    """The accepted views teach wrote to `captures` (annotated images) and its home/ views."""
    out = _ClassViews(cls)
    tier = ImageTier(captures.parent, captures.name)
    k = 0
    for record in tier.records:
        instances = tier.instances(record)
        if not instances:
            continue                                  # a refused view
        k += 1
        view = (tier.frame(record), instances[0].mask)
        (out.held_out if holdout_every and k % holdout_every == 0 else out.support).append(view)
    if (captures / "home").is_dir():
        home = ImageTier(captures, "home")
        out.held_out += [(home.frame(r), home.instances(r)[0].mask) for r in home.records if home.instances(r)]
    return out


def _features(embedder: Embedder, views: Sequence[tuple[np.ndarray, np.ndarray]], copies: int,
              rng: np.random.Generator) -> np.ndarray:
    """(N, D) raw backbone features of the masked views, each also under `copies` other lamps."""
    cfg = embedder.backbone.config
    crops = []
    for rgb, mask in views:
        for c in range(copies + 1):
            img = rgb if c == 0 else photometric_jitter(rgb, rng)
            try:
                crops.append(make_crop(img, mask, cfg.input_size, cfg.fill))
            except PreprocessError:
                break
    if not crops:
        return np.zeros((0, cfg.dim), np.float32)
    return np.concatenate([embedder.backbone.embed(np.stack(crops[i:i + 64])) for i in range(0, len(crops), 64)])


def rendered_views(model: str, params: LiveOnboardParams) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, mask) clean renders of sim part `model` over its stable poses x elevations x azimuths."""
    from sim.tiers.views import reconstruction_views

    return [(rgb, mask) for _info, rgb, mask in reconstruction_views(model, params.rendered_elevations_deg,
                                                                     params.rendered_azimuths,
                                                                     params.rendered_size_px)]


def onboard_live(classes: Sequence[LiveClass], out: Path, work: Path, teach: TeachFn,
                 params: LiveOnboardParams = LiveOnboardParams(), backbone: str = DEFAULT_BACKBONE,
                 log: Callable[[str], None] = print, progress: bool = True) -> tuple[Inventory, dict]:
    """Build the inventory of `classes` at `out` (must not exist or be empty) on the cell `teach`
    drives (see the module docstring); `work` keeps the raw inventory and every class's captures.
    Returns (inventory, summary: per-class teach results, split sizes, head training, fusion
    calibration, wall times in s). Raises InventoryError when a class could not be taught."""
    t0 = time.perf_counter()
    names = [c.name for c in classes]
    if len(set(names)) != len(names):
        raise InventoryError(f"class names repeat in {names}")
    if Path(out).exists() and any(Path(out).iterdir()):
        raise InventoryError(f"{out} exists and is not empty; pick a new directory or delete it first")
    work = Path(work)
    bb = make_backbone(backbone)
    raw_dir = work / "raw_inventory"
    if not (raw_dir / "manifest.json").is_file():
        Inventory.create(raw_dir, bb.identity, provenance={"built_by": "caliper-cell onboard --live (teach stage)"})
    raw = Recognizer.load(raw_dir)
    summary: dict = {"classes": {}, "timing_s": {}}
    # 1. teach every class (a class already in the raw inventory from an earlier, stopped run is kept)
    for c in classes:
        captures = work / "captures" / c.name
        if c.name in raw.class_names:
            log(f"{c.name}: taught in an earlier run ({captures}); kept")
            summary["classes"][c.name] = {"teach": "earlier run"}
            continue
        result = teach(c, raw, captures)
        summary["classes"][c.name] = {"teach": result.to_dict()}
        log(f"{c.name}: {result.status}, {result.accepted} views accepted of {len(result.captures)} taken "
            f"({len(result.views_skipped)} skipped), {result.faces} face(s), {result.wall_s:.0f} s")
        if result.status != "enrolled":
            raise InventoryError(f"teaching {c.name} did not finish ({result.status}): {result.reason}; "
                                 "run the same command again to go on from this class")
    summary["timing_s"]["teach"] = time.perf_counter() - t0
    # 2. read the captures back and split them
    t1 = time.perf_counter()
    views = [read_class_views(work / "captures" / c.name, c, params.holdout_every) for c in classes]
    for v in views:
        if not v.support or not v.held_out:
            raise InventoryError(f"{v.cls.name}: {len(v.support)} support and {len(v.held_out)} held-out views; "
                                 "teach it again with more views (--azimuths) or a smaller holdout_every")
        summary["classes"][v.cls.name].update(n_support_views=len(v.support), n_held_out=len(v.held_out))
    # 3. features and the head
    rng = np.random.default_rng([params.seed, 15])
    embedder = Embedder(bb)
    real = [_features(embedder, [(f.rgb, m) for f, m in v.support], params.photometric_copies, rng) for v in views]
    rendered = []
    for v in tqdm(views, desc="rendered views", disable=not progress):
        rendered.append(_features(embedder, rendered_views(v.cls.model, params), params.photometric_copies, rng)
                        if v.cls.model else np.zeros((0, bb.config.dim), np.float32))
    labels = np.arange(len(classes))
    s_feats = np.concatenate([r if len(r) else q for r, q in zip(rendered, real)])
    s_labels = np.concatenate([np.full(len(r) if len(r) else len(q), i) for i, r, q in zip(labels, rendered, real)])
    q_feats = np.concatenate(real)
    q_labels = np.concatenate([np.full(len(q), i) for i, q in zip(labels, real)])
    summary["timing_s"]["features"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)    # tiny batches: one thread is faster on a shared 2-core machine (perception.head)
    try:
        head_t, losses = train_head(s_feats, s_labels, q_feats, q_labels,
                                    EpisodeConfig(k_shot=params.k, episodes=params.episodes, seed=params.seed),
                                    progress=progress)
    finally:
        torch.set_num_threads(threads)
    head_path = work / "head.onnx"
    export_head_onnx(head_t, head_path, bb.config.dim)
    head = OnnxHead(head_path)
    summary["head"] = {"episodes": params.episodes, "loss_first": float(losses[:50].mean()),
                       "loss_last": float(losses[-50:].mean()), "support_rows": int(len(s_feats)),
                       "query_rows": int(len(q_feats))}
    summary["timing_s"]["head"] = time.perf_counter() - t2
    # 4. the inventory: banks through the head, live profiles of the support views
    t3 = time.perf_counter()
    inv = Inventory.create(out, bb.identity, head_file=head_path, support_k=params.k, support_seed=params.seed,
                           provenance={"built_by": "caliper-cell onboard --live", "classes": names,
                                       "holdout_every": params.holdout_every, "work": str(work)})
    for v, r, q in zip(views, rendered, real):
        r = r[np.sort(rng.choice(len(r), min(params.rendered_per_class, len(r)), replace=False))] if len(r) else r
        emb = head.embed(np.concatenate([r, q]))
        sources = np.array(["rendered"] * len(r) + ["real"] * len(q))
        meas = [measure(f.depth, m, f.intrinsics) for f, m in v.support]
        reliable = [m for m in meas if m.reliable]
        if not reliable:
            raise InventoryError(f"{v.cls.name}: no support view gave a reliable size; teach it again")
        inv.add_class(v.cls.name, v.cls.coarse, SupportBank(emb, sources), SizeProfile.from_measurements(reliable),
                      {"source": "caliper-cell onboard --live", "captures": str(work / "captures" / v.cls.name),
                       "rendered_views": int(len(r)), "captured_views": len(v.support)})
    # 5. fusion on the held-out views only
    rec = Recognizer.load(out)
    pools = rec.pools
    q_emb, q_meas, y = [], [], []
    for i, v in enumerate(views):
        for f, m in v.held_out:
            try:
                q_emb.append(rec.embedder.embed_masks(f.rgb, [m])[0])
            except PreprocessError:
                continue
            q_meas.append(measure(f.depth, m, f.intrinsics))
            y.append(i)
    scores = appearance_scores(np.stack(q_emb), pools)
    L = size_log_posteriors(np.array([(m.major_m or np.nan, m.minor_m or np.nan, float(m.reliable)) for m in q_meas]),
                            rec.profiles)
    y = np.array(y)
    # the cell acts only on sure decisions (posterior softmax(fused / tau) above a floor): calibrate
    # on that posterior, not on argmax accuracy (perception.fusion.calibrate says why)
    cal = calibrate(scores, L, y, objective="log_posterior", tau=POSTERIOR_TAU)
    fusion = FusionParams(cal.params.theta, cal.params.lam, RULE_OUT_Z_DEFAULT)
    posterior = np.exp(true_class_log_posterior(fuse(scores, L, fusion)[0], y, POSTERIOR_TAU))
    fit = {"objective": f"mean log posterior of the true class (tau {POSTERIOR_TAU})",
           "accuracy_fused": cal.accuracy, "accuracy_appearance": float(np.mean(np.argmax(scores, axis=1) == y)),
           "posterior_median": float(np.median(posterior)), "posterior_min": float(posterior.min())}
    inv.set_fusion(fusion, dict(fit, calibrated_on=f"{len(y)} held-out captured views (home views and every "
                                                   f"{params.holdout_every}th view), none in a support pool"))
    summary["fusion"] = {"theta": fusion.theta, "lambda": fusion.lam, "n_held_out": len(y), "objective": fit["objective"],
                         **{f"held_out_{k}": v for k, v in fit.items() if k != "objective"}}
    summary["timing_s"]["inventory"] = time.perf_counter() - t3
    summary["timing_s"]["total"] = time.perf_counter() - t0
    log(f"inventory of {len(classes)} classes -> {out}: fusion theta {fusion.theta:.2f}, lambda {fusion.lam:.4f} "
        f"(held-out: accuracy {cal.accuracy:.1%} with fusion, {fit['accuracy_appearance']:.1%} appearance alone, "
        f"true-class posterior median {fit['posterior_median']:.2f}; {len(y)} views)")
    return Inventory.load(out), summary
