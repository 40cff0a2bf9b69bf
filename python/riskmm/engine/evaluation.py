"""Evaluation: every metric of DESIGN §7 on one split, and the robustness sweep (paper Fig. 5).

Per batch of test samples (``batch_size``, default 1) the model runs stage 2 under
``torch.no_grad``; ``model.detect`` gives boxes, scores and predicted futures. What goes
into :class:`riskmm.metrics.MetricAccumulator`:

* detection (``ap@0.3/0.5/0.7``): predicted ``boxes [K, 7]`` → (x, y, l, w, yaw) against the
  sample's GT boxes (all classes), BEV rotated IoU;
* prediction (``epa``): detections above ``model.score_threshold`` with their ``future [K, 6, 2]``
  against the GT futures (``gt_future_valid``);
* occupancy (``occupancy_auc``, ``soft_iou``): ``sigmoid(outputs["occupancy"])`` against the
  occupancy target, probabilities rounded to 1e-4 (bounds the AUC table; changes the AUC only by
  the ties this creates);
* planning (``ade``, ``cr``, ``box_collision_rate``, ``cr_gt``): the ego's row of
  ``outputs["plan"]`` (ego first among each sample's vehicles; its own frame is the ego frame)
  with the current pose prepended, against the GT ego future; the other road users for CR are all
  GT boxes with their GT futures (ego frame). ``cr_gt`` is the CR of the GT ego trajectory (the
  human reference), same code. Samples whose ego future is not fully valid are left out of
  planning;
* ``bits_per_frame``: ``outputs["bits"] [B, A]`` summed over the non-ego agents (what the ego
  receives), mean over frames; 0 when the model shares nothing (no ``bits``, or ``model.fusion =
  none``, whose fusion reads the ego alone, so the others need not send);
* ``latency_ms``: wall time of forward + detect per sample (a batch's time over its size; mean,
  the first batch excluded as warm-up when there are more; NaN with a shared perception);
* risk map (``risk_lift``, ``risk_entropy``; models with a risk map only): the ego's row of
  ``outputs["risk_map"]`` on its conflict cells (:mod:`riskmm.metrics.risk`).

References, computed in the same pass with the same accumulator code: ``constant_velocity``
(each vehicle keeps its current speed and heading, i.e. the ego drives straight on at
``veh_speed``: ADE, CR, box-collision rate), ``route_cv`` (the ego keeps its current speed along
the centre line of the lane its route command selects, ``veh_route``: "know the route, keep the
speed", no learning) and ``gt_trajectory`` (CR and box-collision rate of the GT ego future).

JSON: ``{"metrics": {...}, "references": {"constant_velocity": {...}, "route_cv": {...},
"gt_trajectory": {...}},
"meta": {...}, "ci95": {metric: [lo, hi]}, "references_ci95": {...}}``, where ``metrics`` holds
the twelve DESIGN §7 keys (and ``risk_lift`` / ``risk_entropy`` for a model with a risk map); a
metric with no data (e.g. no GT box in the split) is ``null``. Intervals: 95 % bootstrap over the
test scenes (DESIGN §4; ``n_boot`` resamples, seeded): one accumulator per scene, resampled with
:func:`riskmm.metrics.bootstrap.bootstrap`; ``result["bootstrap"]`` holds the resampled values
(the same resamples for every model evaluated on the same scenes with the same seed, so two rows
can be compared pairwise) and is not written to JSON.

Sweep (``--sweep``): the paper's grid, one setting changed at a time from the clean data: position
noise ``data.pos_noise_std`` 0.2 … 1.0 m, heading noise ``data.heading_noise_std`` 0.2 … 1.0°,
delay ``data.delay_ms`` 100 … 500 ms (the delay needs the raw 10 Hz frames: ``riskmm synth
--raw-frames``; on key frames alone every delay selects the previous key frame). Writes the
sweep JSON and a figure of AP@0.5, AP@0.7, EPA, ADE and CR against each perturbation.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from riskmm.batch import ego_rows
from riskmm.config import Config
from riskmm.engine.checkpoint import perception_fingerprint
from riskmm.engine.distributed import to_device
from riskmm.engine.runlog import mpc_failure_count
from riskmm.engine.source import SampleSource
from riskmm.frames import KEY_DT, ROUTE_SPACING, box7_to_5
from riskmm.frenet import path_pose
from riskmm.metrics.accumulator import MetricAccumulator
from riskmm.metrics.bootstrap import N_BOOT, bootstrap, ci95, ratio_table

#: The metrics of DESIGN §7, in table order.
METRICS = (
    "ap@0.3",
    "ap@0.5",
    "ap@0.7",
    "epa",
    "occupancy_auc",
    "soft_iou",
    "ade",
    "cr",
    "box_collision_rate",
    "cr_gt",
    "bits_per_frame",
    "latency_ms",
)

#: The paper's robustness grid (Fig. 5): data config key -> values.
SWEEP_GRID = {
    "pos_noise_std": (0.2, 0.4, 0.6, 0.8, 1.0),
    "heading_noise_std": (0.2, 0.4, 0.6, 0.8, 1.0),
    "delay_ms": (100.0, 200.0, 300.0, 400.0, 500.0),
}
SWEEP_LABELS = {
    "pos_noise_std": "position noise std (m)",
    "heading_noise_std": "heading noise std (deg)",
    "delay_ms": "communication delay (ms)",
}
SWEEP_METRICS = ("ap@0.5", "ap@0.7", "epa", "ade", "cr")

_DT = KEY_DT


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if torch.is_tensor(t) else np.asarray(t)


def _gt_agents(batch: dict, b: int):
    """All GT road users of sample b as TTC inputs: poses ``[N, 7, 3]`` (now + 6 future steps,
    ego frame), sizes ``[N, 2]``, validity ``[N, 7]``."""
    m = _np(batch["gt_mask"][b]).astype(bool)
    boxes = _np(batch["gt_boxes"][b])[m]
    fut = _np(batch["gt_future"][b])[m]
    fut_yaw = _np(batch["gt_future_yaw"][b])[m]
    valid = _np(batch["gt_future_valid"][b])[m].astype(bool)
    now = boxes[:, [0, 1, 6]][:, None]
    future = np.concatenate([fut, fut_yaw[..., None]], -1)
    poses = np.concatenate([now, future], 1).astype(np.float64)
    valid = np.concatenate([np.ones((len(boxes), 1), bool), valid], 1)
    poses[~valid] = 0.0  # invalid steps may hold padding; they are masked anyway
    return poses, boxes[:, 3:5].astype(np.float64), valid


def perception_outputs(model: nn.Module, batch: dict) -> dict:
    """What a frozen perception computes for ``batch`` (``RiskMM.perception``; for a model
    without that method, ``scene_feature`` + ``det`` + ``pred``): the values a shared perception
    dict holds."""
    if hasattr(model, "perception"):
        return model.perception(batch)
    p = model.scene_feature(batch)
    p["det"] = model.detection_head(p["features"])
    p["pred"] = model.prediction_head(p["features"])
    return p


def route_cv_plan(route, speed: float, steps: int) -> np.ndarray:
    """The ``route_cv`` reference (DESIGN §8): ``steps`` poses ``[steps, 3]`` (x, y, yaw, the
    vehicle's own frame) of keeping the current ``speed`` along its lane route ``route [P, 3]``
    (``veh_route``: the centre line its command selects), every ``KEY_DT`` s."""
    r = torch.as_tensor(route, dtype=torch.float64).cpu()[None]
    s = speed * _DT * torch.arange(1, steps + 1, dtype=torch.float64)[None]
    return path_pose(r, s, ROUTE_SPACING)[0].numpy()


@torch.no_grad()
def mean_ego_risk_map(
    model: nn.Module,
    source: SampleSource,
    *,
    device: torch.device | str = "cpu",
    batch_size: int = 8,
    features=None,
) -> torch.Tensor:
    """``[H·W]``: the model's ego risk map averaged over every sample of ``source`` (the train
    split, for the reference map "the best map that ignores the scene", DESIGN §4 / §8).
    ``features``: a filled ``riskmm.engine.loop.FeatureCache`` of a frozen perception over the
    same source (then only the planning stage runs), else None."""
    device = torch.device(device)
    model.eval()
    total, count = None, 0
    for start in range(0, len(source), batch_size):
        idx = list(range(start, min(start + batch_size, len(source))))
        batch = to_device(source.batch(idx), device)
        f = None if features is None else features.features(model, batch)
        out = model(batch, stage=2) if f is None else model(batch, stage=2, features=f)
        if out.get("risk_map") is None:
            raise ValueError("model: has no risk map")
        w = out["risk_map"][ego_rows(batch)].double().sum(0)
        total = w if total is None else total + w
        count += len(idx)
    if total is None:
        raise ValueError("source: no samples")
    return (total / count).float().cpu()


def gaussian_map(grid, ahead: float = 12.0, sigma: float = 12.0) -> torch.Tensor:
    """``[H·W]``: a fixed isotropic Gaussian ``ahead`` m in front of the ego (σ ``sigma`` m),
    normalised over the grid's cells: the reference map "look ahead" (DESIGN §4)."""
    from riskmm.models.risk_map import cell_centres

    c = cell_centres(grid, torch.float64)
    d2 = (c[:, 0] - ahead).square() + c[:, 1].square()
    w = torch.exp(-0.5 * d2 / sigma**2)
    return (w / w.sum()).float()


def _new_accumulator(cfg: Config):
    return MetricAccumulator(epa_score_threshold=cfg.model.score_threshold, dt=_DT)


class _Tee:
    """Feeds every ``add_*`` call to several accumulators (the split's and the scene's, of equal
    parameters): :meth:`add` computes a metric's terms once (``MetricAccumulator.<what>_terms``)
    and adds them to each."""

    def __init__(self, *accs):
        self.accs = accs

    def terms(self, what: str, *args):
        return getattr(self.accs[0], f"{what}_terms")(*args)

    def add_terms(self, what: str, terms) -> None:
        for a in self.accs:
            getattr(a, f"add_{what}_terms")(terms)

    def add(self, what: str, *args) -> None:
        self.add_terms(what, self.terms(what, *args))

    def __getattr__(self, name):
        def call(*args, **kwargs):
            for a in self.accs:
                getattr(a, name)(*args, **kwargs)

        return call


class _Accumulators:
    """What one evaluation gathers: per kind (``model``, ``cv`` = constant velocity, ``route_cv``,
    and ``map:<name>`` per reference map) one accumulator over the split and one per scene, the
    bits received per frame, the per-batch latencies and the MPC failures."""

    def __init__(self, cfg: Config, kinds: Sequence[str]):
        self.cfg, self.kinds = cfg, tuple(kinds)
        self.split = {k: _new_accumulator(cfg) for k in self.kinds}
        self.scenes: dict[str, dict[str, MetricAccumulator]] = {}
        self.bits: list[float] = []
        self.latency: list[float] = []
        self.mpc_failures = 0.0
        self.has_risk = False  # some sample's risk map was measured
        self.ref_maps: dict = {}

    def tees(self, scene: str) -> dict[str, _Tee]:
        """Per kind, the split's and ``scene``'s accumulators together."""
        if scene not in self.scenes:
            self.scenes[scene] = {k: _new_accumulator(self.cfg) for k in self.kinds}
        return {k: _Tee(self.split[k], self.scenes[scene][k]) for k in self.kinds}

    def scene_accs(self, kind: str, order: Sequence[str]) -> list[MetricAccumulator]:
        """The scenes' accumulators of ``kind`` in ``order`` (an empty one for a scene that has
        none, e.g. no risk map sample)."""
        return [
            self.scenes[s][kind] if s in self.scenes else _new_accumulator(self.cfg) for s in order
        ]

    @classmethod
    def merged(cls, parts: Sequence[_Accumulators]) -> _Accumulators:
        """One process's view of the whole split from every process's share (ranks in order)."""
        out = cls(parts[0].cfg, parts[0].kinds)
        out.split = {k: MetricAccumulator.merged([p.split[k] for p in parts]) for k in out.kinds}
        names = sorted({s for p in parts for s in p.scenes})
        out.scenes = {
            s: {
                k: MetricAccumulator.merged([p.scenes[s][k] for p in parts if s in p.scenes])
                for k in out.kinds
            }
            for s in names
        }
        out.bits = [b for p in parts for b in p.bits]
        out.latency = [t for p in parts for t in p.latency]
        out.mpc_failures = sum(p.mpc_failures for p in parts)
        out.has_risk = any(p.has_risk for p in parts)
        out.ref_maps = parts[0].ref_maps
        return out


@torch.no_grad()
def evaluate(
    model: nn.Module,
    source: SampleSource,
    cfg: Config,
    *,
    device: torch.device | str = "cpu",
    progress: bool = False,
    desc: str = "eval",
    n_boot: int = N_BOOT,
    boot_seed: int = 0,
    risk_override=None,
    perception: dict | None = None,
    batch_size: int = 1,
    reference_maps: dict[str, torch.Tensor] | None = None,
    dist=None,
) -> dict:
    """Every metric (module docstring) of ``model`` on the samples of ``source``, with 95 %
    bootstrap intervals over the test scenes (``n_boot`` resamples, seed ``boot_seed``; 0
    disables them). ``risk_override``: ``"uniform"`` evaluates the model with its risk map
    replaced by the uniform one, a map tensor ``[H·W]`` with it replaced by that fixed map
    (``RiskMap.override``; the ablations "does the plan depend on / read the scene through the
    map?").

    ``perception``: a dict (filled on first use) from the samples of a batch (scenario, ego,
    timestamp) to the model's perception outputs (:func:`perception_outputs`),
    shared by models with one frozen perception (planner variants warm-started from one
    ``stage1.pt``): each is computed once, by the first model evaluated with the dict; a model
    whose perception weights differ from that one's is refused (ValueError). ``latency_ms`` is
    then NaN (only the planning stage would be timed) and ``meta["perception_cached"]`` says
    so.

    ``batch_size``: samples per forward (> 1 is faster; ``latency_ms`` is then the batch's time
    divided by its size; the metrics depend on it only through float rounding, as the batched
    convolutions sum in another order: equal to 1e-5 relative in the tests).

    ``reference_maps``: name -> a fixed ego-frame map ``[H·W]`` (sums to 1; e.g. the mean learned
    ego map over the train split, :func:`mean_ego_risk_map`, or :func:`gaussian_map`): the
    ``risk_lift`` that map scores on the same samples' conflict cells, in ``result
    ["reference_maps"][name]`` (with ``ci95``; its resamples under ``result["bootstrap"]
    ["reference_maps"]``, paired with the model's) — what a map that ignores the scene gets
    (DESIGN §4).

    ``dist``: a :class:`riskmm.engine.distributed.Dist` of a torchrun job: every process
    evaluates its share of the batches (a contiguous block, in rank order) and every process gets
    the whole split's result (the processes' accumulators gathered and merged in rank order, so
    the frames keep their order), so validation during training keeps every rank busy instead of
    waiting in a collective."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: must be an int >= 1, got {batch_size!r}")
    device = torch.device(device)
    model.eval()
    risk_map = getattr(model, "risk_map", None)
    if risk_override is not None and risk_map is None:
        raise ValueError("risk_override: this model has no risk map")
    old_override = getattr(risk_map, "override", None)
    if risk_map is not None:
        risk_map.override = risk_override
    try:
        ref_maps = reference_maps or {}
        accs = _accumulate(
            model, source, cfg, device, progress, desc, perception, batch_size, ref_maps, dist
        )
        return _result(accs, cfg, model, device, n_boot, boot_seed, perception, batch_size)
    finally:
        if risk_map is not None:
            risk_map.override = old_override


def _accumulate(
    model, source, cfg, device, progress, desc, perception, batch_size, ref_maps, dist
) -> _Accumulators:
    """Runs the model over ``source`` (this process's share of the batches) and feeds every
    metric's accumulators; under torchrun, returns every process's shares merged."""
    from tqdm import tqdm

    if perception is not None:
        fp = perception_fingerprint(model)
        if perception.setdefault("__perception__", fp) != fp:
            raise ValueError(
                "perception: cached under another perception (share it only between models that "
                "froze the same stage-1 weights)"
            )
    accs = _Accumulators(cfg, ("model", "cv", "route_cv", *(f"map:{n}" for n in ref_maps)))
    accs.ref_maps = ref_maps
    rank, world = (dist.rank, dist.world) if dist is not None and dist.active else (0, 1)
    # contiguous shares, merged in rank order: the frames keep the single-process order (AP
    # breaks score ties by frame order)
    every = list(range(0, len(source), batch_size))
    share = -(-len(every) // world)
    starts = every[rank * share : (rank + 1) * share]
    sig = _decode_signature(model)
    risk_map = getattr(model, "risk_map", None)
    error = None
    try:
        for start in tqdm(starts, desc=desc, unit="batch", disable=not progress):
            idx = list(range(start, min(start + batch_size, len(source))))
            batch = to_device(source.batch(idx), device)
            tees = [accs.tees(str(s)) for s in batch["scenario"]]
            key = None if perception is None else _batch_key(batch)
            outputs, dets = _forward(model, batch, perception, key, device, accs)
            # What depends only on the batch and the shared perception is computed once per batch
            # and kept in ``perception`` (the same numbers for every model sharing it): the
            # detection / prediction terms (given the decoding settings), the occupancy terms of a
            # perception that includes the occupancy head, the references' planning terms and the
            # conflict cells.
            memo = _Memo(perception, key)
            _add_detections(tees, dets, outputs, model, batch, cfg, memo.at("detection", sig))
            shared_occ = perception is not None and "occupancy" in perception[key]
            _add_occupancy(tees, outputs, batch, memo.at("occupancy") if shared_occ else _Memo())
            _add_planning(tees, outputs, batch, cfg, memo.at("references"))
            accs.has_risk |= _add_risk(tees, outputs, batch, risk_map, ref_maps, memo)
            accs.bits.extend(_bits(outputs, batch, cfg, len(idx)))
    except Exception as e:  # noqa: BLE001 - taken to the meeting point below with a peer
        if world == 1:
            raise
        error = e
    if world > 1:
        import torch.distributed as td

        from riskmm.engine.distributed import agree_on_failure

        # a share that failed: every process raises here (naming it), none waits in the gather
        agree_on_failure(dist, error)
        parts: list = [None] * world
        td.all_gather_object(parts, accs)
        accs = _Accumulators.merged(parts)
    return accs


def _batch_key(batch: dict) -> tuple:
    """The samples of a batch, (scenario, ego, timestamp) each: a shared perception's key."""
    return tuple(zip(batch["scenario"], batch["ego_id"], batch["timestamp"], strict=True))


def _decode_signature(model: nn.Module) -> tuple | None:
    """The settings :meth:`RiskMM.detect` decodes the perception's heads with (None: unknown,
    so decoded terms are not shared)."""
    c = getattr(model, "config", None)
    if c is None or not hasattr(model, "detect"):
        return None
    keys = ("score_threshold", "pre_nms_top_k", "nms_iou", "max_detections", "anchor_sizes")
    return tuple(repr(getattr(c, k, None)) for k in (*keys, "anchor_z", "anchor_yaws"))


class _Memo:
    """Values computed once per batch and kept in the shared perception dict under ``(tag,
    batch key, *extra)`` (:func:`_accumulate`); without a perception dict (or with an extra of
    None: not shareable) every value is computed."""

    def __init__(self, store: dict | None = None, key: tuple | None = None, tag: tuple = ()):
        self.store, self.key, self.tag = store, key, tag

    def at(self, *tag) -> _Memo:
        shareable = self.store is not None and all(t is not None for t in tag)
        return _Memo(self.store if shareable else None, self.key, (*self.tag, *tag))

    def get(self, compute: Callable[[], object]):
        if self.store is None:
            return compute()
        k = (self.tag, self.key)
        if k not in self.store:
            self.store[k] = compute()
        return self.store[k]


def _forward(model, batch, perception, key, device, accs: _Accumulators):
    """Stage 2 of ``model`` on ``batch`` (the shared perception ``perception[key]`` when given),
    timed: ``(outputs, detections)``; with a shared perception the detections are left to
    :func:`_add_detections` (None), which decodes them only when it has not kept their terms."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    if perception is None:
        outputs = model(batch, stage=2)
    else:
        if key not in perception:
            perception[key] = perception_outputs(model, batch)
            t0 = time.perf_counter()  # the perception is shared: time the planning stage
        outputs = model(batch, stage=2, features=perception[key])
    dets = model.detect(outputs) if perception is None else None
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    accs.latency.append(1000.0 * (time.perf_counter() - t0) / len(batch["scenario"]))
    accs.mpc_failures += mpc_failure_count(outputs) or 0.0
    return outputs, dets


def _add_detections(tees, dets, outputs, model, batch, cfg, memo: _Memo) -> None:
    """AP (boxes, BEV) and EPA (detections with their futures) per sample (``dets``: the
    decoded detections, or None to decode ``outputs`` when the terms are not kept)."""

    def terms():
        decoded = model.detect(outputs) if dets is None else dets
        out = []
        for b, det in enumerate(decoded):
            m = _np(batch["gt_mask"][b]).astype(bool)
            gt = _np(batch["gt_boxes"][b])[m]
            pb, ps = _np(det["boxes"]).astype(np.float64), _np(det["scores"]).astype(np.float64)
            gt5 = box7_to_5(gt).astype(np.float64)
            fut = _np(det["future"]).astype(np.float64).reshape(len(pb), cfg.data.future, 2)
            gt_fut = _np(batch["gt_future"][b])[m]
            gt_valid = _np(batch["gt_future_valid"][b])[m].astype(bool)
            tee = tees[b]["model"]
            out.append(
                (
                    tee.terms("detection", box7_to_5(pb), ps, gt5),
                    tee.terms("prediction", pb[:, :2], fut, gt[:, :2], gt_fut, gt_valid, ps),
                )
            )
        return out

    for b, (det_terms, pred_terms) in enumerate(memo.get(terms)):
        tees[b]["model"].add_terms("detection", det_terms)
        tees[b]["model"].add_terms("prediction", pred_terms)


def _add_occupancy(tees, outputs, batch, memo: _Memo) -> None:
    def terms():
        occ = np.round(_np(torch.sigmoid(outputs["occupancy"].float())), 4)
        occ_gt = _np(batch["occupancy"])
        return [
            tee["model"].terms("occupancy", occ[b : b + 1], occ_gt[b : b + 1])
            for b, tee in enumerate(tees)
        ]

    for b, t in enumerate(memo.get(terms)):
        tees[b]["model"].add_terms("occupancy", t)


def _add_planning(tees, outputs, batch, cfg, memo: _Memo) -> None:
    """ADE, CR and box-collision rate of the ego's plan and of the references (constant
    velocity, route_cv) against the GT ego future; samples without a full ego future are left
    out. ``memo`` keeps the references' terms (they depend on the batch only)."""
    plan = _np(outputs["plan"]).astype(np.float64)
    steps = cfg.data.future + 1
    zero = np.zeros((1, 1, 3))
    scenarios = []  # (sample, ego's row, GT plan, TTC inputs) of each planning scenario
    for b, row in enumerate(ego_rows(batch)):
        ego_v = int(torch.nonzero(batch["veh_is_ego"][b]).flatten()[0])
        if not bool(batch["veh_future_valid"][b, ego_v].all()):
            continue
        gt_plan = np.concatenate([zero, _np(batch["veh_future"][b, ego_v])[None]], 1)
        size = _np(batch["veh_size"][b, ego_v])[None].astype(np.float64)
        agents, agent_size, valid = _gt_agents(batch, b)
        scenarios.append(
            (b, ego_v, row, gt_plan, (size, agents[None], agent_size[None], valid[None]))
        )

    def reference_terms():
        out = []
        for b, ego_v, _, gt_plan, inputs in scenarios:
            speed = float(batch["veh_speed"][b, ego_v])
            const = np.zeros((1, steps, 3))
            const[0, :, 0] = speed * _DT * np.arange(steps)
            refs = {"cv": tees[b]["cv"].terms("planning", const, gt_plan, *inputs)}
            if "veh_route" in batch:
                rcv = route_cv_plan(batch["veh_route"][b, ego_v], speed, steps - 1)
                rcv = np.concatenate([zero, rcv[None]], 1)
                refs["route_cv"] = tees[b]["route_cv"].terms("planning", rcv, gt_plan, *inputs)
            out.append(refs)
        return out

    for (b, _, row, gt_plan, inputs), refs in zip(
        scenarios, memo.get(reference_terms), strict=True
    ):
        planned = np.concatenate([zero, plan[row][None]], 1)
        tees[b]["model"].add("planning", planned, gt_plan, *inputs)
        for kind, t in refs.items():
            tees[b][kind].add_terms("planning", t)


def _add_risk(tees, outputs, batch, risk_map, ref_maps, memo: _Memo) -> bool:
    """risk_lift / risk_entropy of the ego's row of W_r, and of each reference map, on the same
    conflict cells (kept in ``memo``: they depend on the batch and the grid only); returns whether
    the model has a risk map to measure."""
    from riskmm.metrics import risk as risk_metrics

    if outputs.get("risk_map") is None or risk_map is None:
        return False
    rows = ego_rows(batch)
    cells = memo.at("conflict_cells", repr(risk_map.grid)).get(
        lambda: risk_metrics.batch_conflict_cells(batch, risk_map.centres, risk_map.grid)[rows]
    )
    w = outputs["risk_map"][rows]
    maps = {"model": w}
    for name, ref in ref_maps.items():
        maps[f"map:{name}"] = ref.to(w.device, w.dtype).reshape(1, -1).expand_as(w)
    for kind, m in maps.items():
        lifts, ents = risk_metrics.lift(m, cells).cpu(), risk_metrics.entropy(m).cpu()
        for b, tee in enumerate(tees):
            tee[kind].add_risk(lifts[b : b + 1], ents[b : b + 1])
    return True


def _bits(outputs, batch, cfg, n: int) -> list[float]:
    """Bits each sample's ego received (the non-ego agents' shares); 0 without sharing."""
    if "bits" not in outputs or cfg.model.fusion == "none":
        return [0.0] * n
    bt = _np(outputs["bits"]).astype(np.float64)
    am = _np(batch["agent_mask"]).astype(bool) if "agent_mask" in batch else None
    out = []
    for b in range(bt.shape[0]):
        row = bt[b] if am is None else bt[b][am[b][: bt.shape[1]]]
        out.append(float(row[1:].sum()))
    return out


def _result(accs: _Accumulators, cfg, model, device, n_boot, boot_seed, perception, batch_size):
    """The result dict (module docstring) from the gathered accumulators."""
    m = accs.split["model"].compute()
    c = accs.split["cv"].compute()
    rc = accs.split["route_cv"].compute()
    lat = accs.latency[1:] if len(accs.latency) > 1 else accs.latency
    metrics = {k: m[_ACC_NAME.get(k, k)] for k in METRICS[:-2]}
    metrics["bits_per_frame"] = float(np.mean(accs.bits)) if accs.bits else float("nan")
    # with a shared (cached) perception only the planning stage was timed: not comparable
    metrics["latency_ms"] = float(np.mean(lat)) if lat and perception is None else float("nan")
    if accs.has_risk:  # a model with a risk map
        metrics["risk_lift"], metrics["risk_entropy"] = m["risk_lift"], m["risk_entropy"]
    refs = {
        "constant_velocity": {"ade": c["ade"], "cr": c["cr"], "box_collision_rate": c["box_cr"]},
        "gt_trajectory": {"ade": 0.0, "cr": m["cr_gt"], "box_collision_rate": m["box_cr_gt"]},
        "route_cv": {"ade": rc["ade"], "cr": rc["cr"], "box_collision_rate": rc["box_cr"]},
    }
    order = sorted(accs.scenes)
    out = {
        "metrics": metrics,
        "references": refs,
        "meta": {
            "frames": int(m["frames_detection"]),
            "planning_scenarios": int(m["scenarios_planning"]),
            "scenes": len(order),
            "scene_names": order,
            "perception_cached": perception is not None,
            "mpc_failures": accs.mpc_failures,
            "device": str(device),
            "batch_size": batch_size,
            "bootstrap": {"resamples": n_boot, "seed": boot_seed, "unit": "test scene"},
        },
    }
    names = list(accs.ref_maps)
    if names:
        out["reference_maps"] = {}
        for name in names:
            r = accs.split[f"map:{name}"].compute()
            out["reference_maps"][name] = {
                "risk_lift": r["risk_lift"],
                "risk_entropy": r["risk_entropy"],
            }
    # Per scene (sorted names), the (numerator, denominator) of every ratio metric: what a
    # bootstrap over scenes and training seeds needs (riskmm.metrics.bootstrap.ratio_bootstrap;
    # not JSON).
    rk = MetricAccumulator.RATIO_KEYS
    out["ratio_tables"] = {
        "metrics": ratio_table(accs.scene_accs("model", order), rk),
        "constant_velocity": ratio_table(accs.scene_accs("cv", order), rk),
        "route_cv": ratio_table(accs.scene_accs("route_cv", order), rk),
        "reference_maps": {n: ratio_table(accs.scene_accs(f"map:{n}", order), rk) for n in names},
    }
    if n_boot:
        _intervals(out, accs, order, n_boot, boot_seed, "risk_lift" in metrics)
    return out


def _intervals(out: dict, accs: _Accumulators, order, n_boot, boot_seed, with_risk) -> None:
    """95 % bootstrap intervals over the scenes (DESIGN §4 Intervals) into ``out["ci95"]`` and
    ``out["references_ci95"]``, and the resampled values into ``out["bootstrap"]`` (the same
    resamples for every model evaluated on the same scenes with the same seed, so rows can be
    compared pairwise; not JSON). bits / latency are not resampled (a cost, not a result)."""
    keys = _BOOT_KEYS + (("risk_lift", "risk_entropy") if with_risk else ())
    bm = bootstrap(accs.scene_accs("model", order), keys, n_boot, boot_seed)
    three = ("ade", "cr", "box_cr")
    bc = bootstrap(accs.scene_accs("cv", order), three, n_boot, boot_seed)
    br = bootstrap(accs.scene_accs("route_cv", order), three, n_boot, boot_seed)
    boot = {_METRIC_NAME.get(k, k): v for k, v in bm.items() if k not in ("cr_gt", "box_cr_gt")}
    boot_cv = {_METRIC_NAME.get(k, k): v for k, v in bc.items()}
    boot_rcv = {_METRIC_NAME.get(k, k): v for k, v in br.items()}
    boot_gt = {"cr": bm["cr_gt"], "box_collision_rate": bm["box_cr_gt"]}
    out["ci95"] = {k: ci95(v) for k, v in boot.items()}
    out["references_ci95"] = {
        "constant_velocity": {k: ci95(v) for k, v in boot_cv.items()},
        "gt_trajectory": {k: ci95(v) for k, v in boot_gt.items()},
        "route_cv": {k: ci95(v) for k, v in boot_rcv.items()},
    }
    out["bootstrap"] = {
        "metrics": boot,
        "constant_velocity": boot_cv,
        "gt_trajectory": {"ade": np.zeros(n_boot), **boot_gt},
        "route_cv": boot_rcv,
    }
    if accs.ref_maps:
        out["bootstrap"]["reference_maps"] = {}
        for name in accs.ref_maps:
            b = bootstrap(accs.scene_accs(f"map:{name}", order), ("risk_lift",), n_boot, boot_seed)
            out["bootstrap"]["reference_maps"][name] = b
            out["reference_maps"][name]["ci95"] = {"risk_lift": ci95(b["risk_lift"])}


# Accumulator keys resampled for the intervals (the METRICS that are results, not costs, in the
# accumulator's names, and the GT trajectory's box-collision rate), and their names in the result.
_METRIC_NAME = {"box_cr": "box_collision_rate"}
_ACC_NAME = {v: k for k, v in _METRIC_NAME.items()}
_BOOT_KEYS = (
    *(_ACC_NAME.get(m, m) for m in METRICS if m not in ("bits_per_frame", "latency_ms")),
    "box_cr_gt",
)


# --------------------------------------------------------------------------------------------
# Robustness sweep


def sweep(
    models: dict[str, nn.Module],
    make_source: Callable[[Config], SampleSource],
    cfg: Config,
    *,
    grid: dict[str, Sequence[float]] = SWEEP_GRID,
    device: torch.device | str = "cpu",
    progress: bool = False,
    only: dict[str, Sequence[str]] | None = None,
    clean: dict[str, dict] | None = None,
    batch_size: int = 1,
) -> dict:
    """Evaluates every model at the clean setting and at each grid point (one data key changed
    at a time). ``make_source(config)`` builds the samples of a setting.

    ``only``: model name -> the grid keys it is evaluated on; on the other keys its entries are
    its clean metrics (for a model the perturbation cannot reach, e.g. ego-only under pose noise
    on the other agents), and ``"copied": [name, ...]`` in the key's entry says so. ``clean``:
    model name -> metrics already computed on the clean setting (skips that evaluation).
    ``batch_size``: :func:`evaluate`'s.

    Returns ``{"clean": {name: metrics}, "<key>": {"values": [...], name: [metrics, ...],
    "copied": [...]}}``."""
    only = only or {}
    clean = dict(clean or {})
    missing = [n for n in models if n not in clean]
    if missing:
        clean_src = make_source(cfg)
        for n in missing:
            clean[n] = evaluate(
                models[n], clean_src, cfg, device=device, n_boot=0, batch_size=batch_size
            )["metrics"]
        del clean_src
    out: dict = {"clean": {n: clean[n] for n in models}}
    for key, values in grid.items():
        entry: dict = {"values": [float(v) for v in values], "copied": []}
        for n in models:
            entry[n] = []
        run = [n for n in models if key in only.get(n, grid)]
        for n in models:
            if n not in run:
                entry[n] = [clean[n] for _ in values]
                entry["copied"].append(n)
        for v in values:
            c = replace(cfg, data=replace(cfg.data, **{key: float(v)}))
            src = make_source(c)
            for n in run:
                r = evaluate(
                    models[n],
                    src,
                    c,
                    device=device,
                    progress=progress,
                    desc=f"{key}={v:g}",
                    n_boot=0,
                    batch_size=batch_size,
                )
                entry[n].append(r["metrics"])
        out[key] = entry
    return out


__all__ = [
    "METRICS",
    "SWEEP_GRID",
    "SWEEP_LABELS",
    "SWEEP_METRICS",
    "evaluate",
    "gaussian_map",
    "mean_ego_risk_map",
    "perception_outputs",
    "route_cv_plan",
    "sweep",
]
