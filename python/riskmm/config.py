"""Configuration: one dataclass ``Config(data, model, train)`` and :func:`load_config` (DESIGN §6).

The shipped configs live in the package (``riskmm/configs/<name>.yaml``): ``demo`` (sized for ~10
minutes of CPU training on 2 cores) and ``paper`` (the paper's settings). A YAML file holds up to
three sections, ``data`` (:class:`DataConfig`), ``model`` (:class:`ModelConfig`) and
``train`` (:class:`TrainConfig`); a key that is not given keeps the dataclass default. Overrides are
``"section.key=value"`` strings whose value is parsed as YAML (``"model.fusion=fcooper"``,
``"train.lr=1e-3"``, ``"data.voxel_size=[0.8, 0.8, 12]"``).

Every key is checked: an unknown key or a value of the wrong type raises ``ValueError`` naming the
key (``model.fusoin: unknown key``); range checks live in each dataclass's ``__post_init__`` and
name the field too. Lists become tuples where the field is a tuple.

This module sits below everything that uses it: it imports neither ``riskmm.data`` nor the compiled
extension (``import riskmm.config`` is cheap and safe in any process).
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import yaml

from riskmm.checks import check_int as _check_int
from riskmm.checks import check_real as _check_real
from riskmm.frames import RAW_DT
from riskmm.grid import BevGrid

FUSION_KINDS = ("none", "fcooper", "v2xvit", "ffnet", "riskmm")
PLANNER_KINDS = ("mpc", "cnn", "cnn_residual", "modular")
RISK_FEATURES = ("residual", "attention")
COST_PARAMS = ("absolute", "residual")
PLAN_FRAMES = ("ego", "route")
MPH = 0.44704  # m/s
COMM_RANGE = 50.0  # metres (DESIGN §2)
# Class groups of V2XPnP's obj_type (riskmm.data.class_of); gt_classes index into this.
CLASS_NAMES = ("vehicle", "truck", "pedestrian")


@dataclass
class DataConfig:
    """The ``data`` section: settings of :class:`riskmm.data.V2XSampleDataset` (defaults: the
    paper's, DESIGN §2). Also importable as ``SampleConfig`` (its name before the move)."""

    history: int = 5  # frames per agent incl. the latest (2 s at 2 Hz)
    future: int = 6  # future key frames (3 s at 2 Hz)
    comm_range: float = COMM_RANGE  # m
    max_agents: int | None = None  # nearest first; None = all in range
    ego: str = "first_cav"  # "first_cav" (smallest positive id) or "all_cavs"
    require_full_history: bool = True  # the ego must have every history frame
    require_full_future: bool = True  # the ego must have every future frame
    # Evaluation range / BEV target grid (x_min, y_min, x_max, y_max), m.
    eval_range: tuple[float, float, float, float] = (-70.4, -40.0, 70.4, 40.0)
    bev_resolution: float = 0.8  # occupancy / flow cells, m
    occupancy_classes: tuple[str, ...] = CLASS_NAMES
    planner_classes: tuple[str, ...] = ("vehicle", "truck")
    # The model's pillar grid (each agent's own frame; the model voxelises with these, the sample
    # keeps the points inside it). z spans roof-mounted (~2 m) and pole-mounted (4.5 - 6+ m)
    # LiDARs, so the ground and objects stay in range for both.
    voxel_size: tuple[float, float, float] = (0.4, 0.4, 12.0)
    pc_range: tuple[float, ...] = (-70.4, -40.0, -8.0, 70.4, 40.0, 4.0)
    # Map per cell: a coarser grid than the targets by default (2 × 0.8 m) to keep the nearest-
    # polyline search and the tensors small; the model maps feature cell (i, j) to map cell
    # (i·res_f/res_m, j·res_f/res_m).
    map_resolution: float = 1.6
    map_polylines: int = 5  # N_m
    map_waypoints: int = 10  # N_w
    map_spacing: float = 1.0  # m between waypoints
    map_max_distance: float = 30.0  # m
    # Robustness study.
    pos_noise_std: float = 0.0  # m
    heading_noise_std: float = 0.0  # deg
    delay_ms: float = 0.0
    seed: int = 0
    # Ego box: the annotation nearest the ego LiDAR within this radius, else this size.
    ego_match_radius: float = 2.0
    ego_size: tuple[float, float] = (4.9, 2.1)
    skip_bad: bool = False

    def __post_init__(self):
        def whole(name: str, low: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name}: must be an int >= {low}, got {v!r}")

        def positive(name: str, n: int | None = None) -> None:
            v = getattr(self, name)
            vals = list(v) if n is not None else [v]
            if (n is not None and len(vals) != n) or not all(
                isinstance(x, int | float) and math.isfinite(x) and x > 0 for x in vals
            ):
                what = f"{n} finite numbers > 0" if n is not None else "a finite number > 0"
                raise ValueError(f"{name}: must be {what}, got {v!r}")

        for name in ("history", "future", "map_polylines"):
            whole(name, 1)
        whole("map_waypoints", 2)
        if self.max_agents is not None:
            whole("max_agents", 1)  # the ego is always one of them
        if self.ego not in ("first_cav", "all_cavs"):
            raise ValueError(f"ego: expected 'first_cav' or 'all_cavs', got {self.ego!r}")
        for name in ("comm_range", "bev_resolution", "map_resolution", "map_spacing"):
            positive(name)
        positive("map_max_distance")
        positive("voxel_size", 3)
        positive("ego_size", 2)
        for name, n in (("eval_range", 4), ("pc_range", 6)):
            v = [float(x) for x in getattr(self, name)]
            h = n // 2
            if (
                len(v) != n
                or not all(math.isfinite(x) for x in v)
                or any(v[i] >= v[i + h] for i in range(h))
            ):
                raise ValueError(f"{name}: expected {n} finite numbers, mins below maxes")
        for name in ("pos_noise_std", "heading_noise_std", "delay_ms", "ego_match_radius"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        for c in (*self.occupancy_classes, *self.planner_classes):
            if c not in CLASS_NAMES:
                raise ValueError(f"occupancy_classes / planner_classes: unknown class {c!r}")

    @property
    def delay_steps(self) -> int:
        """Delay in raw 10 Hz steps, rounded half up."""
        return int(math.floor(self.delay_ms / (RAW_DT * 1000.0) + 0.5))

    def bev_grid(self) -> BevGrid:
        x0, y0, x1, y1 = self.eval_range
        return BevGrid(x0, y0, x1, y1, self.bev_resolution)

    def map_grid(self) -> BevGrid:
        x0, y0, x1, y1 = self.eval_range
        return BevGrid(x0, y0, x1, y1, self.map_resolution)


SampleConfig = DataConfig  # the name before the move (riskmm.data.SampleConfig keeps working)


@dataclass
class ModelConfig:
    """Settings of :class:`riskmm.models.RiskMM` (defaults: the paper-scale model).

    Grids: pillars use ``data.voxel_size`` over ``data.pc_range`` in each agent's own frame; the
    backbone's output (stride ``backbone_out_stride`` w.r.t. the pillar grid) is the fusion grid,
    and its cell size must equal ``data.bev_resolution`` (the occupancy / flow target grid), which
    :class:`Config` checks.
    """

    # --- scenario awareness (paper Sec. III-A) ---
    channels: int = 64  # C: feature channels of F_l .. F_p
    pfn_channels: int = 64  # PillarVFE output channels
    backbone_layers: tuple[int, ...] = (3, 5, 8)  # conv layers per block (PointPillars RPN)
    backbone_strides: tuple[int, ...] = (2, 2, 2)
    backbone_channels: tuple[int, ...] = (64, 128, 256)
    upsample_strides: tuple[float, ...] = (1, 2, 4)  # per block, relative to that block's output
    upsample_channels: tuple[int, ...] = (128, 128, 128)
    backbone_out_stride: int = 2  # stride of the fused feature w.r.t. the pillar grid
    temporal_heads: int = 4
    temporal_downsample: int = 1  # temporal MHSA runs at this extra stride (1 = full grid)
    compression_ratio: int = 2  # r: C -> C/r channels on the wire
    share_dtype: str = "float16"  # bits are counted at this dtype of the compressed tensor
    fusion: str = "riskmm"  # one of FUSION_KINDS
    # OpenCOOD's ``proj_first``: move every agent's points into the ego frame (its shared pose)
    # before the pillars, so every agent's BEV features are computed on the ego grid and the warp
    # is the identity; false: each agent encodes in its own frame and the features are warped
    # (bilinear resampling, which blurs them by up to a cell).
    project_first: bool = False
    fusion_heads: int = 4
    use_map: bool = True
    map_channels: int = 64
    map_heads: int = 4
    # --- detection / prediction heads ---
    # Anchor sizes (length, width, height) and centre z per class of riskmm.data.CLASS_NAMES
    # (vehicle, truck, pedestrian); two yaws each (0, 90 degrees), as OpenCOOD's PointPillars.
    anchor_sizes: tuple[tuple[float, float, float], ...] = (
        (3.9, 1.6, 1.56),
        (8.0, 3.0, 3.0),
        (0.8, 0.6, 1.73),
    )
    anchor_z: tuple[float, ...] = (-1.0, -0.6, -0.9)
    anchor_yaws: tuple[float, ...] = (0.0, math.pi / 2)
    pos_iou: float = 0.6  # anchor-GT BEV IoU for a positive
    neg_iou: float = 0.45  # below this a negative
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    score_threshold: float = 0.2
    nms_iou: float = 0.15
    max_detections: int = 100
    det_weight: float = 1.0
    box_weight: float = 2.0
    dir_weight: float = 0.2
    pred_weight: float = 0.25  # the L2 distance (m) is ~10x the detection terms untrained
    # Detections kept per class before rotated NMS (highest scores): bounds NMS on an untrained
    # head whose scores all pass score_threshold.
    pre_nms_top_k: int = 1000
    # --- risk recognition and planning (paper Sec. III-B/C) ---
    occupancy_weight: float = 1.0
    flow_weight: float = 1.0
    risk_heads: int = 4
    risk_queries: str = "gt"  # vehicles for the risk map in training: "gt" or "detections"
    cost_hidden: int = 64
    r_floor: float = 1e-3  # smallest eigenvalue of each R_k
    q_floor: float = 0.0
    planner: str = "mpc"  # one of PLANNER_KINDS: the learned MPC, the CNN baseline, the modular
    v_max: float = 80.0 * MPH  # m/s, the paper's speed constraint
    u_min: tuple[float, float] | None = None  # optional control bounds (a m/s², δ rad)
    u_max: tuple[float, float] | None = None
    relinearize: bool = False  # re-solve once around the solved speeds
    # ops.mpc_solve's backend: "auto" (Rust on CPU; on CUDA ops.mpc.AUTO_DEVICE_BACKEND, the
    # faster of a host round trip through Rust and the torch twin per benches/gpu.py), "rust"
    # (on CUDA: the round trip) or "torch" (the twin on the model's device).
    mpc_backend: str = "auto"
    plan_weight: float = 1.0
    collision_penalty: float = 0.0  # > 0: RiskMM* (safety-reinforced)
    # --- levers that make the planner read the risk map (issue 15; paper config: all off) ---
    # Every planner (MPC cost map, CNN baselines) also reads each vehicle's route command
    # (left / straight / right, from the heading change over the next 40 m of its recorded path:
    # the sample's veh_command, riskmm.data.route)
    # and its current speed.
    route_command: bool = False
    # F_r = LayerNorm(F_v + attention) ("residual", the paper) or LayerNorm(attention) alone
    # ("attention"): then everything the cost map knows of the scene went through W_r.
    risk_feature: str = "residual"
    # The cost map also reads where the vehicle looks: the W_r-weighted mean of features of each
    # cell's position in the vehicle's own frame (distance ahead / to the side).
    risk_geometry: bool = False
    # Weight of an auxiliary loss on W_r: cross-entropy against the uniform distribution over
    # each vehicle's conflict cells (the cells near road users that come within 10 m of its GT
    # path; DESIGN §4 risk_lift). 0: W_r is learned from planning alone (the paper).
    risk_supervision: float = 0.0
    # "absolute": g, h as the MLP gives them (the paper); "residual": g = -Q (x_cv + Δ), the MLP's
    # g outputs are offsets Δ (m, m/s, m, rad; scaled by cost_scale) from the constant-velocity
    # state x_cv, so the untrained planner is constant velocity and learning acts on the offsets.
    cost_param: str = "absolute"
    cost_scale: float = 1.0
    # The frame the MPC plans in: "ego" (the paper: s, l, φ in each vehicle's own frame at t, the
    # dynamics linearised about driving straight on) or "route": s, l, φ along the vehicle's lane
    # route (the sample's veh_route: the centre line its command selects, riskmm.data.route), so
    # a turn is motion along s and the linearisation is about following the lane; the plan is
    # mapped back to (x, y, yaw) (riskmm.frenet). With cost_param "residual" the untrained
    # planner is then route_cv (current speed along the route).
    plan_frame: str = "ego"
    # The stage that trains the occupancy and flow heads: 2 (the paper: they belong to risk
    # recognition, trained with the planner) or 1: with scenario awareness (the paper: "the
    # occupancy map is for perception, the risk map for planning"), so that a frozen perception
    # (train.freeze_perception) includes them and stage 2 trains the risk map and the cost map
    # alone on the cached F_p and F_p' (a stage-2 step then costs the planning stage only).
    occupancy_stage: int = 2
    # Every planner also reads each vehicle's current acceleration along its heading (the
    # sample's veh_accel, from its last three key frames) beside its speed.
    accel_input: bool = False

    def __post_init__(self):
        if self.fusion not in FUSION_KINDS:
            raise ValueError(f"fusion: expected one of {FUSION_KINDS}, got {self.fusion!r}")
        if self.planner not in PLANNER_KINDS:
            raise ValueError(f"planner: expected one of {PLANNER_KINDS}, got {self.planner!r}")
        if self.mpc_backend not in ("auto", "rust", "torch"):
            raise ValueError(
                f"mpc_backend: expected 'auto', 'rust' or 'torch', got {self.mpc_backend!r}"
            )
        if self.risk_feature not in RISK_FEATURES:
            raise ValueError(
                f"risk_feature: expected one of {RISK_FEATURES}, got {self.risk_feature!r}"
            )
        if self.cost_param not in COST_PARAMS:
            raise ValueError(f"cost_param: expected one of {COST_PARAMS}, got {self.cost_param!r}")
        if self.occupancy_stage not in (1, 2) or isinstance(self.occupancy_stage, bool):
            raise ValueError(f"occupancy_stage: expected 1 or 2, got {self.occupancy_stage!r}")
        if self.plan_frame not in PLAN_FRAMES:
            raise ValueError(f"plan_frame: expected one of {PLAN_FRAMES}, got {self.plan_frame!r}")
        _check_real("risk_supervision", self.risk_supervision, 0.0)
        _check_real("cost_scale", self.cost_scale, 0.0, strict=True)
        if self.share_dtype not in ("float16", "float32"):
            raise ValueError(
                f"share_dtype: expected 'float16' or 'float32', got {self.share_dtype!r}"
            )
        if self.risk_queries not in ("gt", "detections"):
            raise ValueError(
                f"risk_queries: expected 'gt' or 'detections', got {self.risk_queries!r}"
            )
        for name in (
            "channels",
            "pfn_channels",
            "backbone_out_stride",
            "temporal_heads",
            "temporal_downsample",
            "compression_ratio",
            "fusion_heads",
            "map_channels",
            "map_heads",
            "risk_heads",
            "cost_hidden",
            "max_detections",
            "pre_nms_top_k",
        ):
            _check_int(name, getattr(self, name), 1)
        n = len(self.backbone_layers)
        for name in (
            "backbone_strides",
            "backbone_channels",
            "upsample_strides",
            "upsample_channels",
        ):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: needs {n} entries, one per backbone block")
        if self.channels % self.compression_ratio:
            raise ValueError("compression_ratio: must divide channels")
        for name, heads in (
            ("temporal_heads", self.temporal_heads),
            ("fusion_heads", self.fusion_heads),
            ("risk_heads", self.risk_heads),
        ):
            if self.channels % heads:
                raise ValueError(f"{name}: must divide channels ({self.channels})")
        if self.map_channels % self.map_heads:
            raise ValueError("map_heads: must divide map_channels")
        if len(self.anchor_z) != len(self.anchor_sizes):
            raise ValueError("anchor_z: needs one entry per anchor size")
        if not 0 <= self.neg_iou <= self.pos_iou <= 1:
            raise ValueError("neg_iou / pos_iou: need 0 <= neg_iou <= pos_iou <= 1")
        for name in (
            "det_weight",
            "box_weight",
            "dir_weight",
            "pred_weight",
            "occupancy_weight",
            "flow_weight",
            "plan_weight",
            "collision_penalty",
            "q_floor",
        ):
            _check_real(name, getattr(self, name), 0.0)
        _check_real("r_floor", self.r_floor, 0.0, strict=True)
        _check_real("v_max", self.v_max, 0.0, strict=True)
        if (self.u_min is None) != (self.u_max is None):
            raise ValueError("u_min / u_max: give both or neither")
        if self.u_min is not None and any(
            lo >= hi for lo, hi in zip(self.u_min, self.u_max, strict=True)
        ):
            raise ValueError("u_min / u_max: u_min must be below u_max")

    @property
    def num_anchors(self) -> int:
        """Anchors per BEV cell (sizes × yaws)."""
        return len(self.anchor_sizes) * len(self.anchor_yaws)


@dataclass
class TrainConfig:
    """Settings of ``riskmm train`` (DESIGN §7; defaults: the paper's optimiser and schedule)."""

    steps_stage1: int = 1000  # optimiser steps of stage 1 (scenario awareness alone)
    steps_stage2: int = 1000  # optimiser steps of stage 2 (whole pipeline)
    epochs_stage1: int | None = None  # if set, replaces steps_stage1 (epochs × batches per epoch)
    epochs_stage2: int | None = None
    end_to_end: bool = False  # True: no stage 1, the whole pipeline from the start (Table III)
    batch_size: int = 2
    lr: float = 2e-4
    lr_stage2: float | None = None  # stage 2's peak learning rate (None: lr)
    lr_min_ratio: float = 0.05  # cosine annealing floor, × lr
    weight_decay: float = 0.01
    warmup_steps: int = 0
    grad_clip: float | None = 10.0  # max gradient norm; None disables
    seed: int = 0
    checkpoint_every: int = 100  # steps
    num_threads: int | None = None  # torch threads (None: torch's default)
    # DataLoader workers building the batches (not used with in_memory): an int, or "auto" =
    # cores - 2 (at most 8) where there are more than 4 cores, else 0 (on 2 cores workers measured
    # no gain: benches/RESULTS.md "data"); see riskmm.engine.source.resolve_workers.
    num_workers: int | str = "auto"
    in_memory: bool = False  # build every sample once and train from memory
    # Stage 2 with scenario awareness frozen (pillars ... map encoder, detection and prediction
    # heads: eval mode, no gradients), as the paper's Table II compares planners on identical
    # perception; with feature_cache also F_p of every training sample is computed once (exact:
    # frozen modules in eval mode give the same F_p for the same sample).
    freeze_perception: bool = False
    feature_cache: bool = False
    # Every eval_every optimiser steps (and at each stage end; 0 = off) the validate split is
    # evaluated (under torchrun every process its share) and checkpoints/best.pt kept by
    # select_metric (riskmm.engine.loop).
    eval_every: int = 0
    select_metric: str = "ade"
    # Mixed precision (riskmm.engine.precision): "fp32" (every number as before), "bf16" (CPU or
    # CUDA autocast) or "fp16" (CUDA autocast with loss scaling); numerically delicate parts stay
    # float32 (riskmm.models.islands).
    precision: str = "fp32"
    PRECISIONS: typing.ClassVar[tuple[str, ...]] = ("fp32", "bf16", "fp16")
    # TF32 for float32 matmuls / convolutions on CUDA (Ampere and later), whatever the precision
    # (an fp32 run on an H100 gets it too); no effect off CUDA. Recorded in the run's config.
    tf32: bool = True
    # Timeout (s) of the torchrun job's collectives (torch.distributed's process group: gloo /
    # nccl); a process that waits longer in one (a dead or stuck peer) fails instead of hanging.
    dist_timeout_s: float = 1800.0

    #: The metrics ``select_metric`` may name and which way is better: -1 lower, +1 higher.
    #: (``cr_gt`` does not depend on the model and ``risk_entropy`` has no better side.)
    SELECT_DIRECTION: typing.ClassVar[dict[str, int]] = {
        "ade": -1,
        "cr": -1,
        "box_collision_rate": -1,
        "latency_ms": -1,
        "bits_per_frame": -1,
        "ap@0.3": 1,
        "ap@0.5": 1,
        "ap@0.7": 1,
        "epa": 1,
        "occupancy_auc": 1,
        "soft_iou": 1,
        "risk_lift": 1,
    }

    def __post_init__(self):
        for name in (
            "steps_stage1",
            "steps_stage2",
            "warmup_steps",
            "seed",
            "eval_every",
        ):
            _check_int(name, getattr(self, name), 0)
        if self.num_workers != "auto":
            _check_int("num_workers", self.num_workers, 0)
        if self.select_metric not in self.SELECT_DIRECTION:
            raise ValueError(
                f"select_metric: one of {', '.join(self.SELECT_DIRECTION)}, got "
                f"{self.select_metric!r}"
            )
        if self.precision not in self.PRECISIONS:
            raise ValueError(
                f"precision: one of {', '.join(self.PRECISIONS)}, got {self.precision!r}"
            )
        for name in ("batch_size", "checkpoint_every"):
            _check_int(name, getattr(self, name), 1)
        for name in ("epochs_stage1", "epochs_stage2", "num_threads"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name), 1)
        _check_real("lr", self.lr, 0.0, strict=True)
        if self.lr_stage2 is not None:
            _check_real("lr_stage2", self.lr_stage2, 0.0, strict=True)
        _check_real("lr_min_ratio", self.lr_min_ratio, 0.0)
        if self.lr_min_ratio > 1:
            raise ValueError(f"lr_min_ratio: must be <= 1, got {self.lr_min_ratio!r}")
        _check_real("weight_decay", self.weight_decay, 0.0)
        _check_real("dist_timeout_s", self.dist_timeout_s, 0.0, strict=True)
        if not isinstance(self.tf32, bool):
            raise ValueError(f"tf32: expected true or false, got {self.tf32!r}")
        if self.grad_clip is not None:
            _check_real("grad_clip", self.grad_clip, 0.0, strict=True)


@dataclass
class Config:
    """The whole configuration: ``data`` (samples), ``model``, ``train``."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        pillar = self.data.voxel_size[0]
        if abs(self.data.voxel_size[0] - self.data.voxel_size[1]) > 1e-9:
            raise ValueError("data.voxel_size: pillars must be square in x and y")
        fused = pillar * self.model.backbone_out_stride
        if abs(fused - self.data.bev_resolution) > 1e-6:
            raise ValueError(
                f"data.bev_resolution: must equal data.voxel_size[0] × model.backbone_out_stride "
                f"= {fused:g} m (the fused feature grid is the target grid), got "
                f"{self.data.bev_resolution:g}"
            )

    def to_dict(self) -> dict:
        """Plain Python (lists, numbers, strings): what ``config.yaml`` of a run holds."""
        return {name: _plain(dataclasses.asdict(getattr(self, name))) for name in _SECTIONS}

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w") as f:
            yaml.safe_dump(self.to_dict(), f, sort_keys=False)


_SECTIONS = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig}


def shipped_configs() -> list[str]:
    """Names of the configs shipped inside the package (``demo``, ``paper``)."""
    root = resources.files("riskmm") / "configs"
    return sorted(p.name[: -len(".yaml")] for p in root.iterdir() if p.name.endswith(".yaml"))


def load_config(
    name_or_path: str | os.PathLike = "demo", overrides: typing.Iterable[str] = ()
) -> Config:
    """A :class:`Config` from a shipped name (``"demo"``, ``"paper"``) or a YAML path, with
    ``"section.key=value"`` overrides applied in order. Raises ``ValueError`` naming the key for an
    unknown key or a bad value, and naming the file for a missing or unreadable one."""
    return _with_overrides(_read_yaml(name_or_path), overrides)


def apply_overrides(config: Config | dict, overrides: typing.Iterable[str] = ()) -> Config:
    """``config`` (a :class:`Config` or its ``to_dict()``, e.g. a checkpoint's) with
    ``"section.key=value"`` overrides applied in order, checked like :func:`load_config`."""
    raw = config.to_dict() if isinstance(config, Config) else dataclasses_copy(config)
    return _with_overrides(raw, overrides)


def dataclasses_copy(raw: dict) -> dict:
    """A copy of a nested config dict deep enough that overrides never touch the original."""
    if not isinstance(raw, dict):
        raise ValueError(f"config: expected a mapping of sections, got {type(raw).__name__}")
    return {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}


def _with_overrides(raw: dict, overrides: typing.Iterable[str]) -> Config:
    if isinstance(overrides, str):
        raise ValueError("overrides: expected a list of 'section.key=value' strings, got one str")
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"overrides: expected 'section.key=value', got {item!r}")
        key, _, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not dot or section not in _SECTIONS or not name:
            raise ValueError(f"{key.strip()}: expected data.<key>, model.<key> or train.<key>")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"{key.strip()}: cannot parse value {text!r}: {e}") from None
        raw.setdefault(section, {})[name] = value
    return config_from_dict(raw)


def config_from_dict(raw: dict) -> Config:
    """A :class:`Config` from nested plain values (a YAML document), checked key by key."""
    if not isinstance(raw, dict):
        raise ValueError(f"config: expected a mapping of sections, got {type(raw).__name__}")
    unknown = set(raw) - set(_SECTIONS)
    if unknown:
        raise ValueError(f"{sorted(unknown)[0]}: unknown section (expected data, model, train)")
    parts = {}
    for section, cls in _SECTIONS.items():
        values = raw.get(section) or {}
        if not isinstance(values, dict):
            raise ValueError(f"{section}: expected a mapping, got {type(values).__name__}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, value in values.items():
            if name not in names:
                raise ValueError(f"{section}.{name}: unknown key")
            kwargs[name] = _coerce(f"{section}.{name}", value, hints[name])
        try:
            parts[section] = cls(**kwargs)
        except ValueError as e:
            raise ValueError(f"{section}.{e}") from None
    return Config(**parts)


def _read_yaml(name_or_path) -> dict:
    text_name = os.fspath(name_or_path)
    if text_name in shipped_configs():
        text = (resources.files("riskmm") / "configs" / f"{text_name}.yaml").read_text()
        where = f"shipped config {text_name!r}"
    else:
        if not os.path.isfile(text_name):
            raise ValueError(
                f"{text_name}: no such config file "
                f"(shipped configs: {', '.join(shipped_configs())})"
            )
        with open(text_name) as f:
            text = f.read()
        where = text_name
    try:
        raw = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"{where}: not valid YAML: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected a mapping of sections")
    return raw


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Checks ``value`` against the field's annotation; lists become tuples for tuple fields."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(key, value, a)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if errors else f"{key}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(key, v, args[0]) for v in value)
        if len(args) != len(value):
            raise ValueError(f"{key}: expected {len(args)} entries, got {len(value)}")
        return tuple(_coerce(key, v, a) for v, a in zip(value, args, strict=True))
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise ValueError(f"{key}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


__all__ = [
    "CLASS_NAMES",
    "COMM_RANGE",
    "DataConfig",
    "SampleConfig",
    "apply_overrides",
    "FUSION_KINDS",
    "PLANNER_KINDS",
    "Config",
    "ModelConfig",
    "TrainConfig",
    "config_from_dict",
    "load_config",
    "shipped_configs",
]
