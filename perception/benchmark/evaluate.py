"""The paper's evaluation protocol (Sec. 5) on a benchmark folder: Tables 1-5, interference
with the Proposition-1 bound, separability, localisation recall, the domain gap, and the
end-to-end accuracy of the K = max(ks) recognizer built from these stages (endtoend.py).

Accuracy is over matched detections only. Support-dependent numbers are means over `n_draws`
random support draws per K; McNemar uses the first draw. A pool of budget K holds min(K, n)
views of a class whose bank has n views. Fusion (theta, lambda) is calibrated once on RLI12
(CALIPER, largest K, first draw) and frozen; nothing is tuned on Test. End to end, one
inventory (its support drawn once, by the evaluation's seed) runs `Recognizer.recognize` on
every Test image, missed instances counted wrong (`Evaluation.endtoend`).
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.bank import SupportBank
from perception.benchmark.baselines import LinearClassifier, prototype_scores
from perception.benchmark.endtoend import score_endtoend
from perception.benchmark.layout import write_json
from perception.benchmark.metrics import confusion, interference, mcnemar, separability_matrix
from perception.benchmark.pipeline import Pipeline
from perception.fusion import RULE_OUT_Z_DEFAULT, FusionParams, calibrate, fuse, size_log_posteriors
from perception.head import OnnxHead, l2_normalise
from perception.inventory import Inventory
from perception.recognizer import Recognizer
from perception.size_profile import SizeProfile


@dataclass(frozen=True)
class EvalConfig:
    ks: tuple[int, ...] = (1, 5, 10)
    n_draws: int = 100
    seed: int = 0
    linear_draws: tuple[int, ...] = (5, 2, 1)   # Table 2: K=1 five draws, K=5 two partitions, K=10 all
    sep_max_views: int = 120
    endtoend: bool = True                       # score the K = max(ks) recognizer end to end on Test


def _pool_rows(rng: np.random.Generator, rows_per_class: list[np.ndarray], k: int) -> list[np.ndarray]:
    return [r if len(r) <= k else np.sort(rng.choice(r, k, replace=False)) for r in rows_per_class]


def _max_scores(q: np.ndarray, bank: np.ndarray, pools: list[np.ndarray]) -> np.ndarray:
    return np.stack([(q @ bank[p].T).max(axis=1) for p in pools], axis=1)


@dataclass
class Embedded:
    """Embeddings of every set under one head (unit rows)."""

    render: np.ndarray
    real: np.ndarray
    si10: np.ndarray
    test: np.ndarray
    rli: np.ndarray


class Evaluation:
    """Runs the protocol; `run()` returns the results dict that report.py renders."""

    def __init__(self, pipe: Pipeline, cfg: EvalConfig = EvalConfig()) -> None:
        self.pipe, self.cfg = pipe, cfg
        ds = pipe.ds
        self.training, self.probes = ds.training, ds.probes
        self.classes18 = self.training + self.probes
        fr, self.cr = pipe.features("render")
        ft, ct = pipe.features("tv1")
        real_rows = np.flatnonzero(ct.extra % pipe.cfg.real_stride == 0)
        self.ft, self.ct_labels, self.ct_meas = ft[real_rows], ct.labels[real_rows], ct.meas[real_rows]
        self.fr = fr
        self.fs, cs = pipe.features("si10")
        self.cs_labels, self.cs_meas = cs.labels, cs.meas
        self.fq, cq = pipe.features("test")
        self.q_labels, self.q_meas = cq.labels, cq.meas
        self.fl, cl = pipe.features("rli")
        self.l_labels, self.l_meas = cl.labels, cl.meas
        idx18 = {c: i for i, c in enumerate(self.classes18)}
        self.y_test = np.array([idx18[c] for c in self.q_labels], int)
        self.y_rli = np.array([idx18[c] for c in self.l_labels], int)
        self.is_train_q = self.y_test < len(self.training)
        ob = pipe.onboarding()
        self.onboarding = ob
        self.profiles16 = [ob[c].profile for c in self.training]
        self.profiles18 = self.profiles16 + [self._probe_profile(p) for p in self.probes]
        self.L16 = size_log_posteriors(self.q_meas[self.is_train_q], self.profiles16)
        self.L18 = size_log_posteriors(self.q_meas, self.profiles18)
        self.L_rli = size_log_posteriors(self.l_meas, self.profiles16)
        # bank rows: rendered | real | SI10 stacked into one support matrix per head
        nr, nt = len(fr), len(self.ft)
        self.rows_rendered = [np.flatnonzero(self.cr.labels == c) for c in self.training]
        self.rows_real = [nr + np.flatnonzero(self.ct_labels == c) for c in self.training]
        self.rows_mixed = [np.concatenate([a, b]) for a, b in zip(self.rows_rendered, self.rows_real)]
        self.rows_probe = [nr + nt + np.flatnonzero(self.cs_labels == p) for p in self.probes]

    def _probe_profile(self, probe: str) -> SizeProfile:
        m = self.cs_meas[(self.cs_labels == probe) & (self.cs_meas[:, 2] > 0.5)]
        if not len(m):
            raise ValueError(f"no SI10 view of {probe} has a reliable size; the live profile cannot be made")
        return SizeProfile.from_extents(m[:, :2])

    def _embed(self, head) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(support matrix, test, rli, ...) unit embeddings under `head` (None = raw features)."""
        emb = (lambda f: l2_normalise(f)) if head is None else head.embed
        bank = np.concatenate([emb(self.fr), emb(self.ft), emb(self.fs)])
        return bank, emb(self.fq), emb(self.fl)

    def _draws(self, k: int, rows16: list[np.ndarray]):
        for r in range(self.cfg.n_draws):
            rng = np.random.default_rng([self.cfg.seed, k, r])
            yield r, _pool_rows(rng, rows16, k), _pool_rows(rng, self.rows_probe, k)

    # ------------------------------------------------------------ per-method correctness
    def _support_method(self, name: str, head, k: int, rows16, fusion: FusionParams | None, proto: bool = False):
        """Per draw correctness: dict setting -> (n_draws, Q_setting) bool, plus per-draw preds."""
        bank, q, _ = self._embed(head)
        q16 = q[self.is_train_q]
        y16 = self.y_test[self.is_train_q]
        out = {"16": [], "18": [], "16_fused": [], "18_fused": [], "pred18": [], "pred18_fused": [],
               "capture": [], "capture_fused": [], "bound": [], "bound_violations": 0}
        n16 = len(self.training)
        for r, p16, pN in self._draws(k, rows16):
            if proto:
                s16 = prototype_scores(q, [bank[p] for p in p16])
                sN = prototype_scores(q, [bank[p] for p in pN])
            else:
                s16, sN = _max_scores(q, bank, p16), _max_scores(q, bank, pN)
            s18 = np.concatenate([s16, sN], axis=1)
            pred16 = np.argmax(s16[self.is_train_q], axis=1)
            pred18 = np.argmax(s18, axis=1)
            out["16"].append(pred16 == y16)
            out["18"].append(pred18 == self.y_test)
            out["pred18"].append(pred18)
            if fusion is not None:
                f16, _, _ = fuse(s16[self.is_train_q], self.L16, fusion)
                f18, _, _ = fuse(s18, self.L18, fusion)
                pf18 = np.argmax(f18, axis=1)
                out["16_fused"].append(np.argmax(f16, axis=1) == y16)
                out["18_fused"].append(pf18 == self.y_test)
                out["pred18_fused"].append(pf18)
                # Proposition 1 on Training16 detections (appearance channel)
                st = s18[self.is_train_q]
                cap = interference(st[:, :n16], st[:, n16:])
                sB = _max_scores(q[self.is_train_q], bank, self.rows_probe)
                capB = interference(st[:, :n16], sB)
                out["capture"].append(int(cap.sum()))
                out["bound"].append(int(capB.sum()))
                out["bound_violations"] += int(np.sum(cap & ~capB))
                out["capture_fused"].append(int(np.sum(pf18[self.is_train_q] >= n16)))
        return {kk: (np.array(v) if isinstance(v, list) else v) for kk, v in out.items()}

    def _linear(self, k: int) -> dict:
        """Linear classifier: 16-class trained once on all training data; 18-class retrained per
        enrollment draw (K=1: five draws, K=5: two partitions, K=10: all SI10 views)."""
        X16 = np.concatenate([self.fr, self.ft, self.fl])
        y16 = np.concatenate([[self.training.index(c) for c in self.cr.labels],
                              [self.training.index(c) for c in self.ct_labels],
                              [self.training.index(c) for c in self.l_labels]])
        if not hasattr(self, "_lin16"):
            self._lin16 = LinearClassifier().fit(X16, y16, len(self.training))
        c16 = self._lin16.predict(self.fq[self.is_train_q]) == self.y_test[self.is_train_q]
        n_draws = dict(zip(self.cfg.ks, self.cfg.linear_draws)).get(k, 1)
        c18 = []
        for r in range(n_draws):
            rng = np.random.default_rng([self.cfg.seed, 991, k, r])
            Xs, ys = [X16], [y16]
            for j, rows in enumerate(self.rows_probe):
                local = rows - len(self.fr) - len(self.ft)
                pick = local if len(local) <= k else rng.choice(local, k, replace=False)
                Xs.append(self.fs[pick])
                ys.append(np.full(len(pick), len(self.training) + j))
            clf = LinearClassifier().fit(np.concatenate(Xs), np.concatenate(ys), len(self.classes18))
            c18.append(clf.predict(self.fq) == self.y_test)
        return {"16": np.array([c16]), "18": np.array(c18)}

    # ------------------------------------------------------------ calibration, backbone
    def calibrate_fusion(self, head, k: int) -> dict:
        bank, _, ql = self._embed(head)
        rng = np.random.default_rng([self.cfg.seed, k, 0])
        s = _max_scores(ql, bank, _pool_rows(rng, self.rows_mixed, k))
        cal = calibrate(s, self.L_rli, self.y_rli)
        no_fusion = float(np.mean(np.argmax(s, axis=1) == self.y_rli))
        return {"theta": cal.params.theta, "lambda": cal.params.lam, "rli_acc_fused": cal.accuracy,
                "rli_acc_appearance": no_fusion, "n_rli": int(len(self.y_rli)), "k": k}

    # ------------------------------------------------------------ the protocol
    def run(self) -> dict:
        cfg, pipe = self.cfg, self.pipe
        t0 = time.perf_counter()
        kmax = max(cfg.ks)
        heads = {k: pipe.head(k, "caliper") for k in cfg.ks}
        proto_heads = {k: pipe.head(k, "protonet") for k in cfg.ks}
        calib = self.calibrate_fusion(heads[kmax], kmax)
        fusion = FusionParams(calib["theta"], calib["lambda"])
        t_eval = time.perf_counter()
        res = {"ks": list(cfg.ks), "n_draws": cfg.n_draws, "fusion": calib, "methods": {}}
        for k in tqdm(cfg.ks, desc="evaluating K", disable=not pipe.progress):
            m = res["methods"]
            m.setdefault("raw", {})[k] = self._support_method("raw", None, k, self.rows_mixed, None)
            m.setdefault("linear", {})[k] = self._linear(k)
            m.setdefault("protonet", {})[k] = self._support_method("protonet", proto_heads[k], k, self.rows_mixed,
                                                                   None, proto=True)
            m.setdefault("caliper_rendered", {})[k] = self._support_method("c", heads[k], k, self.rows_rendered, fusion)
            m.setdefault("caliper_real", {})[k] = self._support_method("c", heads[k], k, self.rows_real, fusion)
            m.setdefault("caliper", {})[k] = self._support_method("c", heads[k], k, self.rows_mixed, fusion)
            m.setdefault("raw_rendered", {})[k] = self._support_method("raw", None, k, self.rows_rendered, None)
            m.setdefault("raw_real", {})[k] = self._support_method("raw", None, k, self.rows_real, None)
        res["separability"] = self.separability(heads[kmax])
        res["timing_s"] = {"heads_and_calibration": t_eval - t0, "evaluation": time.perf_counter() - t_eval}
        if cfg.endtoend:
            t_e2e = time.perf_counter()
            res["endtoend"] = self.endtoend(heads[kmax], kmax, replace(fusion, rule_out_z=RULE_OUT_Z_DEFAULT))
            res["endtoend_paper"] = self.endtoend(heads[kmax], kmax, fusion, "_paper")
            res["timing_s"]["endtoend"] = time.perf_counter() - t_e2e
        res["onboarding"] = {c: {"mask_iou": ob.mask_iou, "profile": ob.profile.to_dict()}
                             for c, ob in self.onboarding.items()}
        res["probe_profiles"] = {p: prof.to_dict() for p, prof in zip(self.probes, self.profiles18[len(self.training):])}
        return res

    def inventory(self, head: OnnxHead, k: int, fusion: FusionParams, root: Path) -> Inventory:
        """The inventory of this evaluation at budget k, written to `root` (replaced): the head
        trained at k, the fusion calibrated on RLI12, every training class's rendered+real bank
        (the rows the K draws come from) with its TV1 size profile, every probe's SI10 bank with
        its SI10 profile; support drawn once (k per class) with the evaluation's seed."""
        root = Path(root)
        if root.exists():
            shutil.rmtree(root)
        bank, _, _ = self._embed(head)
        sources = np.array(["rendered"] * len(self.fr) + ["real"] * len(self.ft) + ["enroll"] * len(self.fs))
        inv = Inventory.create(root, self.pipe.backbone().identity, head_file=head.path, fusion=fusion,
                               segmenter={"name": self.pipe.cfg.segmenter, "kwargs": {}}, support_k=k,
                               support_seed=self.cfg.seed,
                               provenance={"built_by": "caliper-cell eval (end-to-end scoring)",
                                           "tiers_fingerprint": self.pipe.ds.fingerprint})
        for cls, rows, prof in zip(self.classes18, self.rows_mixed + self.rows_probe, self.profiles18):
            inv.add_class(cls, self.pipe.ds.coarse(cls), SupportBank(bank[rows], sources[rows]), prof)
        return inv

    def endtoend(self, head: OnnxHead, k: int, fusion: FusionParams, tag: str = "") -> dict:
        """End-to-end scores (endtoend.EndToEndResult.summary) of the budget-k inventory with
        `fusion` on the Test tier, through `Recognizer.load` as the cell loads it; the
        per-instance records go to `<work>/endtoend/records_k<k><tag>.json`."""
        out = self.pipe.work / "endtoend"
        inv = self.inventory(head, k, fusion, out / f"inventory_k{k}{tag}")
        rec = Recognizer.load(inv.root, backbone=self.pipe.backbone())
        result = score_endtoend(rec, self.pipe.ds.tier("Test"), self.pipe.cfg.iou_thr, progress=self.pipe.progress,
                                desc=f"end-to-end Test (K={k})")
        write_json(out / f"records_k{k}{tag}.json", result.to_dict())
        return result.summary()

    def separability(self, head) -> dict:
        """S(A->B) per coarse category on support data only (rendered+real banks, SI10 banks)."""
        bank, _, _ = self._embed(head)
        rng = np.random.default_rng([self.cfg.seed, 5150])
        banks = []
        for rows in self.rows_mixed + self.rows_probe:
            r = rows if len(rows) <= self.cfg.sep_max_views else rng.choice(rows, self.cfg.sep_max_views, replace=False)
            banks.append(bank[r])
        S = separability_matrix(banks)
        out = {}
        coarse = [self.pipe.ds.coarse(c) for c in self.classes18]
        for cat in sorted(set(coarse)):
            idx = [i for i, c in enumerate(coarse) if c == cat]
            out[cat] = {"classes": [self.classes18[i] for i in idx], "S": S[np.ix_(idx, idx)].tolist()}
        return out
