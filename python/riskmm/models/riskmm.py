"""RiskMM (paper Fig. 2): the whole model, read top to bottom as the paper's stages (DESIGN §6).

Scenario awareness (Sec. III-A), per sample in the ego frame at t:

    points ──pillars──▶ canvas per cloud ──backbone──▶ F_l [B, A, T_h, C, H, W]
      ──temporal_fusion──▶ F_t [B, A, C, H, W] ──compression (bits)──▶ shared features
      ──warp_to_ego──▶ [B, A, C, H, W] ──fusion──▶ F_s [B, C, H, W] ──map_encoder──▶ F_p
      ──detection_head / prediction_head──▶ boxes and trajectories (the auxiliary tasks)

With ``model.project_first`` (OpenCOOD's ``proj_first``) the points are moved into the ego frame
by ``agent_to_ego`` before the pillars (``project_points_to_ego``), every agent's features are
computed on the ego grid and the warp is skipped; pose noise then reaches the model through the
projected points instead of the warp.

Risk recognition and planning (Sec. III-B/C, stage 2 only):

    F_p ──occupancy_head──▶ O [B, T, H, W], F_p' ──flow_head──▶ flow [B, T−1, H, W, 2]
    F_p' + vehicles ──risk_map──▶ F_r [ΣV, C], W_r [ΣV, H·W] ──cost_map──▶ Q, R, g, h
      ──planner (MPC)──▶ plan [ΣV, 6, 3]

``model.planner`` picks the planning stage: ``"mpc"`` (the above), ``"cnn"`` (CNNPlanner on F_p:
no risk map, no cost map, no MPC) or ``"modular"`` (ModularPlanner: the model's own detections and
predictions → hand-crafted risk field → the same MPC); ``risk_map`` and ``cost_map`` are None
for the last two. The vehicles are the batch's ``veh_*`` (ego first, ``veh_mask`` order), so plans
line up with ``veh_future``; with ``risk_queries == "detections"`` and the model in eval mode,
each non-ego vehicle's risk-map query sits at the nearest detected box centre within
``QUERY_SNAP`` m (else its GT position): the risk map then attends from what the model perceived.

Training has two stages (``forward(batch, stage)``): stage 1 runs scenario awareness and its two
auxiliary heads (and, with ``model.occupancy_stage = 1``, the occupancy and flow heads: then they
are part of the perception, :meth:`RiskMM.perception`); stage 2 runs everything. ``loss``
returns each term the outputs allow, unweighted as the heads define them (the planner's terms
come weighted from ``planning_loss``), and ``"total"`` = Σ weight·term with each head's
``loss_weights``.
"""

from __future__ import annotations

import torch
from torch import nn

from riskmm.batch import check_batch_fits
from riskmm.config import Config, ModelConfig, SampleConfig
from riskmm.frames import KEY_DT
from riskmm.grid import check_model_grids
from riskmm.metrics.risk import batch_conflict_cells, supervision_loss
from riskmm.models.backbone import BEVBackbone
from riskmm.models.baselines import CNNPlanner, ModularPlanner
from riskmm.models.compression import Compression
from riskmm.models.cost_map import CostMap
from riskmm.models.detection_head import DetectionHead
from riskmm.models.fusion import build_fusion
from riskmm.models.interpret import interpret
from riskmm.models.islands import float32_island
from riskmm.models.map_encoder import MapEncoder
from riskmm.models.occupancy_head import FlowHead, OccupancyHead
from riskmm.models.pillars import PillarVFE
from riskmm.models.planner import MPCPlanner, planning_loss
from riskmm.models.prediction_head import PredictionHead
from riskmm.models.risk_map import GEOMETRY_DIM, RiskMap
from riskmm.models.temporal_fusion import TemporalFusion
from riskmm.models.warp import project_points_to_ego, warp_to_ego

QUERY_SNAP = 2.0  # m: a detection this close to a vehicle stands in for it as a risk query


def check_grids(config: ModelConfig, data: SampleConfig) -> None:
    """The warp needs every agent's pillar grid to cover the evaluation range, and the backbone's
    output (stride ``backbone_out_stride``) must be the fusion / target grid
    (:func:`riskmm.grid.check_model_grids`)."""
    check_model_grids(
        data.pc_range,
        data.eval_range,
        data.voxel_size,
        data.bev_resolution,
        config.backbone_out_stride,
    )


def context_width(cfg: ModelConfig) -> int:
    """Width of the per-vehicle context the planner reads besides F_r: the speed (/10 m/s), with
    ``accel_input`` the acceleration (/4 m/s²) and with ``route_command`` the command (one-hot).
    0 in the paper's configuration (no lever on), where the cost map reads F_r alone."""
    if not (
        cfg.route_command or cfg.risk_geometry or cfg.cost_param == "residual" or cfg.accel_input
    ):
        return 0
    return 1 + (1 if cfg.accel_input else 0) + (3 if cfg.route_command else 0)


def build_planner(
    cfg: ModelConfig, grid, future: int, context: int
) -> tuple[RiskMap | None, CostMap | None, nn.Module]:
    """The planning stage ``model.planner`` names, as ``(risk_map, cost_map, planner)``: the
    one place that reads the string. ``"mpc"``: risk map + cost map + :class:`MPCPlanner`;
    ``"cnn"`` / ``"cnn_residual"``: :class:`CNNPlanner` (direct regression / correction of the
    constant-velocity rollout); ``"modular"``: :class:`ModularPlanner`. ``future``: planned
    poses (``data.future``); ``context``: :func:`context_width`."""
    if cfg.planner == "mpc":
        risk_map = RiskMap(
            cfg.channels,
            cfg.risk_heads,
            grid,
            feature=cfg.risk_feature,
            context=2 + context if cfg.risk_geometry else 0,
            geometry=cfg.risk_geometry,
        )
        cost_map = CostMap(
            cfg.channels,
            steps=future + 1,
            hidden=cfg.cost_hidden,
            r_floor=cfg.r_floor,
            q_floor=cfg.q_floor,
            extra=context + (GEOMETRY_DIM if cfg.risk_geometry else 0),
            param=cfg.cost_param,
            scale=cfg.cost_scale,
            dt=KEY_DT,
        )
        return risk_map, cost_map, MPCPlanner(cfg)
    if cfg.planner in ("cnn", "cnn_residual"):
        cnn = CNNPlanner(
            cfg,
            grid,
            steps=future,
            residual=cfg.planner == "cnn_residual",
            extra=context - 1 if context else 0,  # the context without the speed
        )
        return None, None, cnn
    if cfg.planner == "modular":
        return None, None, ModularPlanner(cfg, steps=future + 1)
    raise ValueError(f"model.planner: unknown planner {cfg.planner!r}")


class RiskMM(nn.Module):
    """The RiskMM model (module docstring).

    Args:
        config: the model settings (a full :class:`riskmm.config.Config` is accepted too, and
            then supplies ``data``).
        data: the sample settings (grids, history length); default ``SampleConfig()`` (paper).

    Submodules (DESIGN §6 names): ``pillars``, ``backbone``, ``temporal_fusion``,
    ``compression``, ``fusion``, ``map_encoder`` (None with ``use_map`` False),
    ``detection_head``, ``prediction_head``, ``occupancy_head``, ``flow_head``, ``risk_map``,
    ``cost_map``, ``planner``.
    """

    def __init__(
        self, config: ModelConfig | Config | None = None, data: SampleConfig | None = None
    ):
        super().__init__()
        if isinstance(config, Config):
            data = data or config.data
            config = config.model
        cfg = config or ModelConfig()
        data = data or SampleConfig()
        check_grids(cfg, data)
        self.config, self.data_config = cfg, data
        self.grid, self.map_grid = data.bev_grid(), data.map_grid()
        c = cfg.channels
        # --- scenario awareness ---
        self.pillars = PillarVFE(
            cfg.pfn_channels, voxel_size=data.voxel_size, pc_range=data.pc_range
        )
        self.backbone = BEVBackbone(
            cfg.pfn_channels,
            c,
            layers=cfg.backbone_layers,
            strides=cfg.backbone_strides,
            channels=cfg.backbone_channels,
            upsample_strides=cfg.upsample_strides,
            upsample_channels=cfg.upsample_channels,
            out_stride=cfg.backbone_out_stride,
        )
        hp, wp = self.pillars.grid_shape
        s = cfg.backbone_out_stride
        if (-(-hp // s), -(-wp // s)) != self.grid.shape:
            raise ValueError(
                f"model.backbone_out_stride: the {hp} x {wp} pillar grid at stride {s} does not "
                f"give the {self.grid.shape} fusion grid"
            )
        self.temporal_fusion = TemporalFusion(c, cfg.temporal_heads, cfg.temporal_downsample)
        self.compression = Compression(c, cfg.compression_ratio, cfg.share_dtype)
        self.fusion = build_fusion(cfg.fusion, c, heads=cfg.fusion_heads)
        self.map_encoder = (
            MapEncoder(c, cfg.map_channels, cfg.map_heads, self.grid, self.map_grid)
            if cfg.use_map
            else None
        )
        # --- auxiliary heads (detection, prediction) ---
        self.detection_head = DetectionHead(cfg, self.grid)
        self.prediction_head = PredictionHead(cfg, self.grid, steps=data.future)
        # --- risk recognition and planning ---
        self.occupancy_head = OccupancyHead(cfg, self.grid, steps=data.future + 1)
        self.flow_head = FlowHead(cfg, self.grid, steps=data.future)
        if cfg.occupancy_stage == 1:  # the heads belong to the perception (model docstring)
            self.PERCEPTION = (*RiskMM.PERCEPTION, "occupancy_head", "flow_head")
        self.risk_map, self.cost_map, self.planner = build_planner(
            cfg, self.grid, data.future, context_width(cfg)
        )

    @property
    def context_width(self) -> int:
        """Width of the per-vehicle planner context (:func:`context_width`)."""
        return context_width(self.config)

    def vehicle_context(self, batch: dict) -> torch.Tensor | None:
        """``[B, V, context_width]`` (see :attr:`context_width`), or None when it is 0."""
        if not self.context_width:
            return None
        parts = [batch["veh_speed"][..., None] / 10.0]
        if self.config.accel_input:
            parts.append(batch["veh_accel"][..., None] / 4.0)
        if self.config.route_command:
            if "veh_command" not in batch:
                raise ValueError(
                    "batch: no veh_command (the route command, riskmm.data.route); build the "
                    "samples with this riskmm"
                )
            parts.append(batch["veh_command"])
        return torch.cat([p.to(batch["veh_pose"].dtype) for p in parts], -1)

    PERCEPTION = (
        "pillars",
        "backbone",
        "temporal_fusion",
        "compression",
        "fusion",
        "map_encoder",
        "detection_head",
        "prediction_head",
    )

    def perception_modules(self) -> list[nn.Module]:
        """Scenario awareness and its auxiliary heads, and with ``model.occupancy_stage = 1`` the
        occupancy and flow heads (what ``train.freeze_perception`` freezes in stage 2; their
        names: ``self.PERCEPTION``)."""
        return [m for name in self.PERCEPTION if (m := getattr(self, name)) is not None]

    def freeze_perception(self, frozen: bool = True) -> None:
        """Stops (or restarts) gradients into :meth:`perception_modules` and keeps them in eval
        mode (batch norms use their running statistics) whatever ``train()`` says."""
        self._perception_frozen = bool(frozen)
        for m in self.perception_modules():
            for p in m.parameters():
                p.requires_grad_(not frozen)
        self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        if getattr(self, "_perception_frozen", False):
            for m in self.perception_modules():
                m.eval()
        return self

    # ------------------------------------------------------------------------------------------
    def scene_feature(self, batch: dict) -> dict[str, torch.Tensor]:
        """Scenario awareness up to F_p: ``{"features": F_p [B, C, H, W], "fused": F_s [B, C, H,
        W], "bits": [B, A] float64}``."""
        agent_mask = batch["agent_mask"].bool()
        if getattr(self.fusion, "ego_only", False):
            # Ego only: the other agents' clouds are never encoded, so they cost nothing and
            # cannot reach the model through the pillars' / backbone's batch statistics.
            agent_mask = agent_mask.clone()
            agent_mask[:, 1:] = False
        hist_valid = batch["agent_hist_valid"].bool()
        time_offset = batch["agent_time_offset"]
        b, a, t = hist_valid.shape
        c, (h, w) = self.config.channels, self.grid.shape
        # LiDAR feature extraction, per agent and history frame (active clouds only).
        active = (agent_mask[..., None] & hist_valid).reshape(-1)  # [B·A·T_h]
        points = batch["points"]
        if self.config.project_first:
            points = project_points_to_ego(points, batch["point_cloud"], batch["agent_to_ego"], t)
        canvas, clouds = self.pillars(points, batch["point_cloud"], active)
        f = self.backbone(canvas).permute(0, 2, 3, 1)  # [n_active, H, W, C] (channels_last)
        f_l = f.new_zeros(b * a * t, h, w, c).index_copy(0, clouds, f)
        f_l = f_l.view(b, a, t, h, w, c).permute(0, 1, 2, 5, 3, 4)  # [B, A, T_h, C, H, W]
        # Temporal fusion (Eq. 1), compression and sharing, warp, multi-agent fusion (Eq. 2).
        f_t = self.temporal_fusion(f_l, hist_valid, time_offset, agent_mask)  # [B, A, C, H, W]
        shared, bits = self.compression(f_t, agent_mask)
        if self.config.project_first:
            warped = shared  # already on the ego grid
        else:
            warped = warp_to_ego(shared, batch["agent_to_ego"], self.grid)
        f_s = self.fusion(warped, agent_mask, batch["agent_is_cav"].bool(), time_offset[..., 0])
        # Map feature extraction.
        f_p = f_s
        if self.map_encoder is not None:
            f_p = self.map_encoder(
                f_s, batch["map_polylines"], batch["map_polyline_mask"], batch["map_cell_index"]
            )
        return {"features": f_p, "fused": f_s, "bits": bits}

    def perception(self, batch: dict) -> dict:
        """Everything :meth:`perception_modules` compute for a batch (what a frozen perception's
        caches hold): :meth:`scene_feature`'s outputs, ``det``, ``pred`` and, with
        ``model.occupancy_stage = 1``, ``occupancy``, ``flow`` and ``occupancy_feature`` (F_p').
        Passed back as ``forward(batch, 2, features=...)``, it gives ``forward(batch, 2)``."""
        out = self.scene_feature(batch)
        out["det"] = self.detection_head(out["features"])
        out["pred"] = self.prediction_head(out["features"])
        if self.config.occupancy_stage == 1:
            out["occupancy"], out["occupancy_feature"] = self.occupancy_head(out["features"])
            out["flow"] = self.flow_head(out["occupancy_feature"])
        return out

    def forward(
        self, batch: dict, stage: int = 2, features: torch.Tensor | dict | None = None
    ) -> dict:
        """Outputs (DESIGN §6): ``features`` F_p [B, C, H, W], ``fused`` F_s, ``bits [B, A]``,
        ``det`` (dict of ``cls [B, n_a, H, W]``, ``box [B, n_a·7, H, W]``, ``dir [B, n_a·2, H,
        W]``), ``pred`` (offsets ``[B, n_a·6·2, H, W]``); stage 2 adds ``occupancy [B, T, H, W]``
        (logits), ``flow [B, T−1, H, W, 2]``, ``plan [ΣV, 6, 3]`` and, with the MPC planner,
        ``risk_map [ΣV, H·W]``, ``cost`` (Q, R, g, h, Z) and ``plan_status [ΣV]``.

        ``features``: scenario awareness computed before (a frozen perception's cache, stage 2
        only), either F_p alone (a tensor: the outputs then hold no ``det`` / ``pred`` and the
        loss no detection / prediction terms, constants for a frozen perception) or a dict of
        those outputs (``features`` and any of ``fused``, ``bits``, ``det``, ``pred``), which are
        passed through; with ``model.occupancy_stage = 1`` the dict may also hold
        ``occupancy_feature`` (F_p'; then the occupancy and flow heads do not run, and ``occupancy``
        / ``flow`` are passed through when given)."""
        if stage not in (1, 2):
            raise ValueError(f"stage: expected 1 or 2, got {stage!r}")
        map_shape = self.map_grid.shape if self.map_encoder is not None else None
        check_batch_fits(batch, self.grid.shape, map_shape, self.data_config.future)
        if features is not None:
            if stage != 2:
                raise ValueError("features: precomputed F_p is for stage 2 only")
            out = dict(features) if isinstance(features, dict) else {"features": features}
        else:
            out = self.perception(batch)
        f_p = out["features"]
        if stage == 1:
            return out
        if "occupancy_feature" in out:  # computed with the perception (occupancy_stage 1)
            f_occ = out["occupancy_feature"]
        else:
            out["occupancy"], f_occ = self.occupancy_head(f_p)  # F_p': the risk map's feature
            out["flow"] = self.flow_head(f_occ)
        veh_mask = batch["veh_mask"].bool()
        speed, size = batch["veh_speed"], batch["veh_size"]
        ctx = self.vehicle_context(batch)  # [B, V, k] or None
        if isinstance(self.planner, MPCPlanner):
            query_ctx = None
            if self.risk_map.context is not None:
                yaw = batch["veh_pose"][..., 2:3]
                query_ctx = torch.cat([yaw.cos(), yaw.sin(), ctx], -1)
            f_r, w_r, geom = self.risk_map(
                f_occ,
                self._risk_queries(out, batch),
                veh_mask,
                batch["veh_pose"][..., 2],
                query_ctx,
            )
            extra = [t for t in (None if ctx is None else ctx[veh_mask], geom) if t is not None]
            cost = self.cost_map(f_r, torch.cat(extra, -1) if extra else None, speed[veh_mask])
            route = batch.get("veh_route") if self.planner.frame == "route" else None
            planned = self.planner(
                cost, speed[veh_mask], size[veh_mask], None if route is None else route[veh_mask]
            )
            out.update(risk_map=w_r, cost=cost, plan=planned["plan"], plan_status=planned["status"])
        elif isinstance(self.planner, CNNPlanner):
            cmd = None if ctx is None else ctx[veh_mask][:, 1:]
            out["plan"] = self.planner(f_p, batch["veh_pose"], veh_mask, speed, cmd)
        else:
            dets = self.detect(out)
            out["plan"] = self.planner(dets, batch["veh_pose"], size, speed, veh_mask)
        return out

    def _risk_queries(self, out: dict, batch: dict) -> torch.Tensor:
        """``[B, V, 2]`` ego-frame positions of the risk map's vehicle queries (module
        docstring)."""
        xy = batch["veh_pose"][..., :2]
        if self.training or self.config.risk_queries != "detections":
            return xy
        xy = xy.clone()
        for b, det in enumerate(self.detect(out)):
            centres = det["boxes"][:, :2].to(xy.dtype)
            if centres.shape[0] == 0:
                continue
            dist, near = torch.cdist(xy[b], centres).min(1)  # [V]
            snap = (dist <= QUERY_SNAP) & ~batch["veh_is_ego"][b].bool()
            xy[b] = torch.where(snap[:, None], centres[near], xy[b])
        return xy

    @float32_island  # every loss term in float32 (riskmm.models.islands)
    def loss(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        """Named loss terms for what ``outputs`` contain, and ``"total"`` (module docstring)."""
        terms: dict[str, torch.Tensor] = {}
        weights: dict[str, float] = {}

        def add(values: dict, head_weights: dict) -> None:
            terms.update(values)
            weights.update({k: float(head_weights.get(k, 1.0)) for k in values})

        if "det" in outputs:  # absent with precomputed (frozen) features
            targets = self.detection_head.targets(batch)  # shared by both auxiliary heads
            det = self.detection_head.loss(outputs["det"], batch, targets)
            add(det, self.detection_head.loss_weights)
            pred = self.prediction_head.loss(outputs["pred"], outputs["det"], batch, targets)
            add(pred, self.prediction_head.loss_weights)
        if "occupancy" in outputs:
            occ = self.occupancy_head.loss(outputs["occupancy"], batch)
            add(occ, self.occupancy_head.loss_weights)
        if "flow" in outputs:
            add(self.flow_head.loss(outputs["flow"], batch), self.flow_head.loss_weights)
        if "plan" in outputs:
            add(planning_loss(outputs["plan"], batch, self.config), {})  # already weighted
        if self.config.risk_supervision > 0 and outputs.get("risk_map") is not None:
            cells = batch_conflict_cells(batch, self.risk_map.centres, self.risk_map.grid)
            risk = supervision_loss(outputs["risk_map"], cells)
            add({"risk": self.config.risk_supervision * risk}, {})  # weighted here
        total = outputs["features"].new_zeros(())
        for k, v in terms.items():
            total = total + weights[k] * v
        terms["total"] = total
        return terms

    @torch.no_grad()
    def detect(self, outputs: dict) -> list[dict]:
        """Per sample: ``boxes [K, 7]``, ``scores [K]``, ``labels [K]``, ``future [K, 6, 2]``
        (ego frame), from the detection and prediction heads (DESIGN §6)."""
        dets = self.detection_head.decode(outputs["det"])
        return self.prediction_head.decode(outputs["pred"], dets)

    def interpret(self, batch: dict) -> list[dict]:
        """Per sample, numpy: ``risk_map [V, H, W]``, ``Q [V, T, 4]``, ``R [V, T, 2, 2]``,
        ``g [V, T, 4]``, ``h [V, T, 2]``, ``plan [V, 6, 3]``, ``veh_ids [V]`` (eval mode, no
        gradients; ``riskmm.models.interpret``)."""
        return interpret(self, batch)
