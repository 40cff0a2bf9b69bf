"""Gathers a whole evaluation split frame by frame and reports every metric of DESIGN §4 at once.

Each ``add_*`` call takes one frame (detection, prediction, occupancy) or one batch of scenarios
(planning) and keeps only the sufficient statistics of the split-level definitions, so the result
is exactly what the plain functions give on the concatenated split:

* detection: per frame the scores and TP flags at each IoU threshold (the greedy matching is per
  frame), AP from their global sort (:mod:`riskmm.metrics.detection`);
* prediction: hits, false positives and counted GT agents (:mod:`riskmm.metrics.prediction`);
* occupancy: positives / negatives per distinct predicted value (AUC) and per-step Soft-IoU sums
  (:mod:`riskmm.metrics.occupancy`). Per-frame counts are buffered and merged into the running
  table only once the buffer holds more entries than the table (and once more in
  :meth:`MetricAccumulator.compute`), so a split of ``K`` entries costs ``O(K log K)`` in all
  rather than a re-merge of everything on every frame. Memory grows with the number of distinct
  predicted values in the split (24 bytes each, at most twice that while a buffer is pending);
  round the probabilities first (e.g. to 1e-3) if that is too much, which changes the metric
  only by the ties it creates;
* planning: displacement sums, and the CR / box-collision flags of the planned *and* of the GT ego
  trajectory (the human reference), both through the same functions
  (:mod:`riskmm.metrics.planning`);
* risk map (:mod:`riskmm.metrics.risk`): sums of the per-sample lift (samples with conflict cells)
  and entropy.

Intervals (DESIGN §4): keep one accumulator per test scene; :meth:`MetricAccumulator.merged`
combines scenes with multiplicities (a bootstrap resample of scenes), and
:func:`riskmm.metrics.bootstrap.bootstrap` recomputes every metric on such resamples.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from riskmm.metrics._inputs import floats, real, to_numpy
from riskmm.metrics.detection import ap_from_matches, frame_matches
from riskmm.metrics.occupancy import (
    auc_counts,
    auc_from_counts,
    merge_counts,
    soft_iou_from_sums,
    soft_iou_sums,
)
from riskmm.metrics.planning import ade, box_collision_flags, collision_flags
from riskmm.metrics.prediction import check_epa_params, epa_counts, epa_from_counts

_Counts = tuple[np.ndarray, np.ndarray, np.ndarray]


class MetricAccumulator:
    """Accumulates one split; :meth:`compute` returns every metric in one dict.

    Args:
        iou_thresholds: AP thresholds, reported as ``"ap@<thr>"``.
        epa_score_threshold: predictions passed to :meth:`add_prediction` with ``pred_scores``
            keep only those with score ``>`` this value (DESIGN §4: EPA uses the predictions above
            the detection score threshold). Without ``pred_scores`` all predictions are used.
        gate, fde_threshold, alpha: EPA parameters (:func:`riskmm.metrics.epa`).
        dt: step length of the planning trajectories (s), > 0.

    Every parameter is checked here (``TypeError`` / ``ValueError`` naming it): thresholds in
    (0, 1], finite reals elsewhere, as the plain metric functions require.

    Keys of :meth:`compute`: ``ap@0.3``, ``ap@0.5``, ``ap@0.7``, ``epa``, ``occupancy_auc``,
    ``soft_iou``, ``ade``, ``cr``, ``box_cr``, ``cr_gt``, ``box_cr_gt`` (CR and box-collision rate
    of the GT ego trajectory), ``risk_lift``, ``risk_entropy``, and the counts
    ``frames_detection``, ``frames_prediction``, ``frames_occupancy``, ``scenarios_planning``.
    A metric with no data is NaN.
    """

    def __init__(
        self,
        *,
        iou_thresholds: Sequence[float] = (0.3, 0.5, 0.7),
        epa_score_threshold: float = 0.0,
        gate: float = 2.0,
        fde_threshold: float = 2.0,
        alpha: float = 0.5,
        dt: float = 0.5,
    ) -> None:
        self.iou_thresholds = tuple(
            real(t, "iou_thresholds", low=0.0, high=1.0, low_open=True) for t in iou_thresholds
        )
        self.epa_score_threshold = real(epa_score_threshold, "epa_score_threshold")
        self.gate, self.fde_threshold, _ = check_epa_params(gate, fde_threshold)
        self.alpha = real(alpha, "alpha")
        self.dt = real(dt, "dt", low=0.0, low_open=True)
        self._det_scores: list[np.ndarray] = []
        self._det_tp: list[np.ndarray] = []
        self._det_gt = 0
        self._det_frames = 0
        self._epa = [0, 0, 0]  # hits, false positives, counted GT
        self._pred_frames = 0
        self._occ_counts: _Counts | None = None  # merged table
        self._occ_buffer: list[_Counts] = []  # per-frame counts not merged yet
        self._occ_buffered = 0  # entries in the buffer
        self._occ_inter: np.ndarray | None = None
        self._occ_denom: np.ndarray | None = None
        self._occ_frames = 0
        self._ade_sum = 0.0
        self._ade_n = 0
        self._flags: dict[str, list[np.ndarray]] = {
            k: [] for k in ("cr", "box_cr", "cr_gt", "box_cr_gt")
        }
        self._lift = [0.0, 0]  # sum of per-sample lifts, samples with conflict cells
        self._entropy = [0.0, 0]

    def add_risk(self, lift: object, entropy: object) -> None:
        """Per-sample ``lift [n]`` (NaN where a sample has no conflict cell) and ``entropy [n]``
        of the ego's risk map (:func:`riskmm.metrics.risk.lift` / ``entropy``)."""
        lv = np.asarray(to_numpy(lift, "lift"), dtype=np.float64).ravel()
        ev = np.asarray(to_numpy(entropy, "entropy"), dtype=np.float64).ravel()
        ok = ~np.isnan(lv)
        self._lift = [self._lift[0] + float(lv[ok].sum()), self._lift[1] + int(ok.sum())]
        self._entropy = [self._entropy[0] + float(ev.sum()), self._entropy[1] + ev.size]

    @classmethod
    def merged(
        cls, parts: Sequence[MetricAccumulator], counts: Sequence[int] | None = None
    ) -> MetricAccumulator:
        """One accumulator holding ``counts[i]`` copies of ``parts[i]`` (default one each): what
        accumulating those splits one after the other would give. Parameters come from
        ``parts[0]``."""
        counts = [1] * len(parts) if counts is None else [int(c) for c in counts]
        if len(counts) != len(parts) or any(c < 0 for c in counts):
            raise ValueError("counts: expected one non-negative count per part")
        if not parts:
            raise ValueError("parts: expected at least one accumulator")
        p0 = parts[0]
        out = cls.__new__(cls)
        out.__dict__.update(
            iou_thresholds=p0.iou_thresholds,
            epa_score_threshold=p0.epa_score_threshold,
            gate=p0.gate,
            fde_threshold=p0.fde_threshold,
            alpha=p0.alpha,
            dt=p0.dt,
        )
        sel = [(p, c) for p, c in zip(parts, counts, strict=True) if c > 0]
        out._det_scores = [a for p, c in sel for _ in range(c) for a in p._det_scores]
        out._det_tp = [a for p, c in sel for _ in range(c) for a in p._det_tp]
        out._det_gt = sum(c * p._det_gt for p, c in sel)
        out._det_frames = sum(c * p._det_frames for p, c in sel)
        out._epa = [sum(c * p._epa[i] for p, c in sel) for i in range(3)]
        out._pred_frames = sum(c * p._pred_frames for p, c in sel)
        tables = []
        for p, c in sel:
            t = p._merge_occupancy()
            if t is not None:
                tables.append((t[0], t[1] * c, t[2] * c))
        out._occ_counts = merge_counts(*tables) if tables else None
        out._occ_buffer, out._occ_buffered = [], 0
        inter = [c * p._occ_inter for p, c in sel if p._occ_inter is not None]
        denom = [c * p._occ_denom for p, c in sel if p._occ_denom is not None]
        out._occ_inter = sum(inter[1:], inter[0]) if inter else None
        out._occ_denom = sum(denom[1:], denom[0]) if denom else None
        out._occ_frames = sum(c * p._occ_frames for p, c in sel)
        out._ade_sum = sum(c * p._ade_sum for p, c in sel)
        out._ade_n = sum(c * p._ade_n for p, c in sel)
        out._flags = {
            k: [f for p, c in sel for _ in range(c) for f in p._flags[k]] for k in p0._flags
        }
        out._lift = [sum(c * p._lift[0] for p, c in sel), sum(c * p._lift[1] for p, c in sel)]
        out._entropy = [
            sum(c * p._entropy[0] for p, c in sel),
            sum(c * p._entropy[1] for p, c in sel),
        ]
        return out

    def add_detection(self, pred_boxes: object, pred_scores: object, gt_boxes: object) -> None:
        """One frame: ``pred_boxes [P, 5]``, ``pred_scores [P]``, ``gt_boxes [G, 5]``."""
        self.add_detection_terms(self.detection_terms(pred_boxes, pred_scores, gt_boxes))

    # Every ``add_<x>(...)`` is ``add_<x>_terms(<x>_terms(...))``: the terms depend only on the
    # arguments and on this accumulator's parameters, so one computation can feed several
    # accumulators of equal parameters (a split's and a scene's) or be kept and added again.

    def detection_terms(self, pred_boxes: object, pred_scores: object, gt_boxes: object):
        """What :meth:`add_detection` adds for one frame (the per-frame greedy matches)."""
        return frame_matches(pred_boxes, pred_scores, gt_boxes, self.iou_thresholds)

    def add_detection_terms(self, terms) -> None:
        scores, tp, n_gt = terms
        self._det_scores.append(scores)
        self._det_tp.append(tp)
        self._det_gt += n_gt
        self._det_frames += 1

    def add_prediction(
        self,
        pred_pos: object,
        pred_future: object,
        gt_pos: object,
        gt_future: object,
        gt_valid: object,
        pred_scores: object | None = None,
    ) -> None:
        """One frame: ``pred_pos [N, 2]``, ``pred_future [N, 6, 2]``, ``gt_pos [M, 2]``,
        ``gt_future [M, 6, 2]``, ``gt_valid [M, 6]``, optional ``pred_scores [N]``."""
        self.add_prediction_terms(
            self.prediction_terms(pred_pos, pred_future, gt_pos, gt_future, gt_valid, pred_scores)
        )

    def prediction_terms(
        self,
        pred_pos: object,
        pred_future: object,
        gt_pos: object,
        gt_future: object,
        gt_valid: object,
        pred_scores: object | None = None,
    ) -> tuple[int, int, int]:
        """What :meth:`add_prediction` adds for one frame: (hits, false positives, counted GT)."""
        if pred_scores is not None:
            pp = floats(pred_pos, "pred_pos", (None, 2), "[N, 2]")
            s = floats(pred_scores, "pred_scores", (pp.shape[0],), f"[{pp.shape[0]}]")
            keep = s > self.epa_score_threshold
            pred_pos = pp[keep]
            pf = to_numpy(pred_future, "pred_future")
            if pf.shape[:1] != (pp.shape[0],):
                raise ValueError(
                    f"pred_future: expected shape [{pp.shape[0]}, F, 2], got {tuple(pf.shape)}"
                )
            pred_future = pf[keep]
        return epa_counts(
            pred_pos, pred_future, gt_pos, gt_future, gt_valid, self.gate, self.fde_threshold
        )

    def add_prediction_terms(self, terms) -> None:
        h, f, c = terms
        self._epa = [self._epa[0] + h, self._epa[1] + f, self._epa[2] + c]
        self._pred_frames += 1

    def add_occupancy(self, pred: object, gt: object) -> None:
        """One frame (or batch): ``pred``, ``gt`` of shape ``[..., T, H, W]``."""
        self.add_occupancy_terms(self.occupancy_terms(pred, gt))

    def occupancy_terms(self, pred: object, gt: object):
        """What :meth:`add_occupancy` adds: the AUC counts and the Soft-IoU sums."""
        return auc_counts(pred, gt), *soft_iou_sums(pred, gt)

    def add_occupancy_terms(self, terms) -> None:
        counts, inter, denom = terms
        if self._occ_inter is not None and self._occ_inter.shape != inter.shape:
            raise ValueError(
                f"pred: has {inter.shape[0]} steps, earlier frames had {self._occ_inter.shape[0]}"
            )
        self._occ_buffer.append(counts)
        self._occ_buffered += counts[0].size
        merged = 0 if self._occ_counts is None else self._occ_counts[0].size
        # Merge once the buffer outgrows the table: each merge costs O(S log S) in the buffered
        # size S, charged to the buffered entries, so the split costs O(K log K) overall.
        if self._occ_buffered > merged:
            self._merge_occupancy()
        self._occ_inter = inter if self._occ_inter is None else self._occ_inter + inter
        self._occ_denom = denom if self._occ_denom is None else self._occ_denom + denom
        self._occ_frames += 1

    def _merge_occupancy(self) -> _Counts | None:
        if self._occ_buffer:
            table = [] if self._occ_counts is None else [self._occ_counts]
            self._occ_counts = merge_counts(*table, *self._occ_buffer)
            self._occ_buffer, self._occ_buffered = [], 0
        return self._occ_counts

    def add_planning(
        self,
        plan: object,
        gt_plan: object,
        ego_size: object,
        agents: object,
        agent_size: object,
        valid: object,
    ) -> None:
        """A batch of scenarios.

        Args:
            plan: ``[B, T, 3]`` planned ego poses (x, y, yaw), step 0 = now (T = 7: ADE uses the
                positions of steps 1..T-1).
            gt_plan: ``[B, T, 3]`` GT ego poses.
            ego_size: ``[B, 2]``; agents ``[B, N, T, 3]``; agent_size ``[B, N, 2]``;
                valid ``[B, N, T]`` (GT agents, the inputs of the TTC op).
        """
        self.add_planning_terms(
            self.planning_terms(plan, gt_plan, ego_size, agents, agent_size, valid)
        )

    def planning_terms(
        self,
        plan: object,
        gt_plan: object,
        ego_size: object,
        agents: object,
        agent_size: object,
        valid: object,
    ) -> dict:
        """What :meth:`add_planning` adds: the four flag arrays and the displacement sum."""
        p, g = to_numpy(plan, "plan"), to_numpy(gt_plan, "gt_plan")
        if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] < 2:
            raise ValueError(f"plan: expected shape [B, T, 3] with T >= 2, got {tuple(p.shape)}")
        if g.shape != p.shape:
            raise ValueError(
                f"gt_plan: expected the shape of plan {tuple(p.shape)}, got {tuple(g.shape)}"
            )
        inputs = (ego_size, agents, agent_size, valid)
        flags = {
            "cr": collision_flags(plan, *inputs, dt=self.dt),
            "box_cr": box_collision_flags(plan, *inputs),
            "cr_gt": collision_flags(gt_plan, *inputs, dt=self.dt),
            "box_cr_gt": box_collision_flags(gt_plan, *inputs),
        }
        b, f = p.shape[0], p.shape[1] - 1
        err = ade(p[:, 1:, :2], g[:, 1:, :2]) if b else 0.0
        return {"flags": flags, "ade_sum": err * b * f, "ade_n": b * f}

    def add_planning_terms(self, terms: dict) -> None:
        if terms["ade_n"]:
            self._ade_sum += terms["ade_sum"]
            self._ade_n += terms["ade_n"]
        for k, v in terms["flags"].items():
            self._flags[k].append(v)

    #: The metrics that are a ratio of two sums over samples (so a resample's value is a ratio of
    #: weighted sums: ``riskmm.metrics.bootstrap.ratio_bootstrap``); AP and the occupancy metrics
    #: are not.
    RATIO_KEYS = ("ade", "cr", "box_cr", "cr_gt", "box_cr_gt", "epa", "risk_lift", "risk_entropy")

    def ratio(self, key: str) -> tuple[float, float]:
        """``(numerator, denominator)`` of a metric of :attr:`RATIO_KEYS`: ``compute()[key]`` is
        their quotient (NaN for a zero denominator), and accumulating several parts adds them."""
        if key == "ade":
            return float(self._ade_sum), float(self._ade_n)
        if key in self._flags:
            parts = self._flags[key]
            flags = np.concatenate(parts) if parts else np.zeros(0, bool)
            return float(flags.sum()), float(flags.size)
        if key == "epa":
            hits, fp, counted = self._epa
            return float(hits - self.alpha * fp), float(counted)
        if key == "risk_lift":
            return float(self._lift[0]), float(self._lift[1])
        if key == "risk_entropy":
            return float(self._entropy[0]), float(self._entropy[1])
        raise KeyError(f"key: {key!r} is not a ratio metric ({', '.join(self.RATIO_KEYS)})")

    def compute(self) -> dict[str, float]:
        """Every metric of the split so far (NaN where no data was added)."""
        out: dict[str, float] = {}
        n_thr = len(self.iou_thresholds)
        scores = np.concatenate(self._det_scores) if self._det_scores else np.zeros(0)
        tp = np.concatenate(self._det_tp, 1) if self._det_tp else np.zeros((n_thr, 0), bool)
        for t, thr in enumerate(self.iou_thresholds):
            ap = ap_from_matches(scores, tp[t], self._det_gt) if self._det_frames else float("nan")
            out[f"ap@{thr:g}"] = ap
        out["epa"] = epa_from_counts(*self._epa, self.alpha)
        counts = self._merge_occupancy()
        if counts is None or self._occ_inter is None or self._occ_denom is None:
            out["occupancy_auc"] = out["soft_iou"] = float("nan")
        else:
            out["occupancy_auc"] = auc_from_counts(*counts)
            out["soft_iou"] = soft_iou_from_sums(self._occ_inter, self._occ_denom)
        out["ade"] = self._ade_sum / self._ade_n if self._ade_n else float("nan")
        for k, parts in self._flags.items():
            flags = np.concatenate(parts) if parts else np.zeros(0, bool)
            out[k] = float(flags.mean()) if flags.size else float("nan")
        out["risk_lift"] = self._lift[0] / self._lift[1] if self._lift[1] else float("nan")
        out["risk_entropy"] = (
            self._entropy[0] / self._entropy[1] if self._entropy[1] else float("nan")
        )
        out["frames_detection"] = float(self._det_frames)
        out["frames_prediction"] = float(self._pred_frames)
        out["frames_occupancy"] = float(self._occ_frames)
        out["scenarios_planning"] = float(sum(len(f) for f in self._flags["cr"]))
        return out
