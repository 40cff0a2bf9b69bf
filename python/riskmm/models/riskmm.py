"""RiskMM (paper Fig. 2): the whole model, read top to bottom as the paper's stages (DESIGN §6).

Scenario awareness (Sec. III-A), per sample in the ego frame at t:

    points ──pillars──▶ canvas per cloud ──backbone──▶ F_l [B, A, T_h, C, H, W]
      ──temporal_fusion──▶ F_t [B, A, C, H, W] ──compression (bits)──▶ shared features
      ──warp_to_ego──▶ [B, A, C, H, W] ──fusion──▶ F_s [B, C, H, W] ──map_encoder──▶ F_p
      ──detection_head / prediction_head──▶ boxes and trajectories (the auxiliary tasks)

Risk recognition and planning (Sec. III-B/C, stage 2 only):

    F_p ──occupancy_head──▶ O [B, T, H, W], F_p' ──flow_head──▶ flow [B, T−1, H, W, 2]
    F_p' + vehicles ──risk_map──▶ F_r [ΣV, C], W_r [ΣV, H·W] ──cost_map──▶ Q, R, g, h
      ──planner (MPC)──▶ plan [ΣV, 6, 3]

Training has two stages (``forward(batch, stage)``): stage 1 runs scenario awareness and its two
auxiliary heads; stage 2 runs everything. ``loss`` returns each term the outputs allow, unweighted
as the heads define them (the planner's terms come weighted by ``planning_loss``), and ``"total"``
= Σ weight·term with each head's ``loss_weights``.

The heads, risk map, cost map and planner are built from the modules that exist in the package
(their files land separately); a missing one is ``None`` and its outputs and losses are absent.
"""

from __future__ import annotations

import importlib
import importlib.util

import torch
from torch import nn

from riskmm.config import Config, ModelConfig
from riskmm.data.sample import SampleConfig
from riskmm.models.backbone import BEVBackbone
from riskmm.models.compression import Compression
from riskmm.models.fusion import build_fusion
from riskmm.models.map_encoder import MapEncoder
from riskmm.models.pillars import PillarVFE
from riskmm.models.temporal_fusion import TemporalFusion
from riskmm.models.warp import warp_to_ego


def _optional(module: str, name: str):
    """``riskmm.models.<module>.<name>`` if that module exists in the package, else None."""
    full = f"riskmm.models.{module}"
    if importlib.util.find_spec(full) is None:
        return None
    return getattr(importlib.import_module(full), name, None)


def check_grids(config: ModelConfig, data: SampleConfig) -> None:
    """The warp needs every agent's pillar grid to cover the evaluation range, and the backbone's
    output (stride ``backbone_out_stride``) must be the fusion / target grid."""
    x0, y0, x1, y1 = data.eval_range
    pr = data.pc_range
    if any(
        abs(a - b) > 1e-6
        for a, b in zip((pr[0], pr[1], pr[3], pr[4]), (x0, y0, x1, y1), strict=True)
    ):
        raise ValueError(
            f"data.pc_range: its x/y extent {(pr[0], pr[1], pr[3], pr[4])} must equal "
            f"data.eval_range {tuple(data.eval_range)} (features are warped on that grid)"
        )
    res = data.voxel_size[0] * config.backbone_out_stride
    if abs(res - data.bev_resolution) > 1e-6:
        raise ValueError(
            f"data.bev_resolution: must equal voxel_size × backbone_out_stride = {res:g} m"
        )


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
        # --- auxiliary heads (detection, prediction) and risk / planning ---
        self.detection_head = self._build("detection_head", "DetectionHead", cfg, self.grid)
        self.prediction_head = self._build("prediction_head", "PredictionHead", cfg, self.grid)
        self.occupancy_head = self._build("occupancy_head", "OccupancyHead", cfg, self.grid)
        self.flow_head = self._build("occupancy_head", "FlowHead", cfg, self.grid)
        self.risk_map = self._build("risk_map", "RiskMap", c, cfg.risk_heads, self.grid)
        self.cost_map = self._build(
            "cost_map",
            "CostMap",
            c,
            steps=data.future + 1,
            hidden=cfg.cost_hidden,
            r_floor=cfg.r_floor,
            q_floor=cfg.q_floor,
        )
        self.planner = self._build("planner", "MPCPlanner", cfg)

    @staticmethod
    def _build(module: str, name: str, *args, **kw) -> nn.Module | None:
        cls = _optional(module, name)
        return cls(*args, **kw) if cls is not None else None

    # ------------------------------------------------------------------------------------------
    def scene_feature(self, batch: dict) -> dict[str, torch.Tensor]:
        """Scenario awareness up to F_p: ``{"features": F_p [B, C, H, W], "fused": F_s [B, C, H,
        W], "bits": [B, A] float64}``."""
        agent_mask = batch["agent_mask"].bool()
        hist_valid = batch["agent_hist_valid"].bool()
        time_offset = batch["agent_time_offset"]
        b, a, t = hist_valid.shape
        c, (h, w) = self.config.channels, self.grid.shape
        # LiDAR feature extraction, per agent and history frame (active clouds only).
        active = (agent_mask[..., None] & hist_valid).reshape(-1)  # [B·A·T_h]
        canvas, clouds = self.pillars(batch["points"], batch["point_cloud"], active)
        f = self.backbone(canvas).permute(0, 2, 3, 1)  # [n_active, H, W, C] (channels_last)
        f_l = f.new_zeros(b * a * t, h, w, c).index_copy(0, clouds, f)
        f_l = f_l.view(b, a, t, h, w, c).permute(0, 1, 2, 5, 3, 4)  # [B, A, T_h, C, H, W]
        # Temporal fusion (Eq. 1), compression and sharing, warp, multi-agent fusion (Eq. 2).
        f_t = self.temporal_fusion(f_l, hist_valid, time_offset, agent_mask)  # [B, A, C, H, W]
        shared, bits = self.compression(f_t, agent_mask)
        warped = warp_to_ego(shared, batch["agent_to_ego"], self.grid)
        f_s = self.fusion(warped, agent_mask, batch["agent_is_cav"].bool(), time_offset[..., 0])
        # Map feature extraction.
        f_p = f_s
        if self.map_encoder is not None:
            f_p = self.map_encoder(
                f_s, batch["map_polylines"], batch["map_polyline_mask"], batch["map_cell_index"]
            )
        return {"features": f_p, "fused": f_s, "bits": bits}

    def forward(self, batch: dict, stage: int = 2) -> dict:
        """Outputs (DESIGN §6): ``features`` F_p, ``bits [B, A]``; with the heads present ``det``
        (dict of cls / box / dir maps) and ``pred`` (offsets); stage 2 adds ``occupancy [B, T, H,
        W]`` (logits), ``flow [B, T−1, H, W, 2]``, ``risk_map [ΣV, H·W]``, ``cost`` (Q, R, g, h),
        ``plan [ΣV, 6, 3]``."""
        if stage not in (1, 2):
            raise ValueError(f"stage: expected 1 or 2, got {stage!r}")
        out = self.scene_feature(batch)
        f_p = out["features"]
        if self.detection_head is not None:
            out["det"] = self.detection_head(f_p)
        if self.prediction_head is not None:
            out["pred"] = self.prediction_head(f_p)
        if stage == 1:
            return out
        risk_feature = f_p
        if self.occupancy_head is not None:
            out["occupancy"], risk_feature = self.occupancy_head(f_p)
        if self.flow_head is not None:
            out["flow"] = self.flow_head(risk_feature)
        if self.risk_map is not None and self.cost_map is not None and self.planner is not None:
            veh_mask = batch["veh_mask"].bool()
            f_r, w_r = self.risk_map(risk_feature, batch["veh_pose"][..., :2], veh_mask)
            cost = self.cost_map(f_r)
            planned = self.planner(cost, batch["veh_speed"][veh_mask], batch["veh_size"][veh_mask])
            out.update(risk_map=w_r, cost=cost, plan=planned["plan"], plan_status=planned["status"])
        return out

    def loss(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        """Named loss terms for what ``outputs`` contain, and ``"total"`` (module docstring)."""
        terms: dict[str, torch.Tensor] = {}
        weights: dict[str, float] = {}

        def add(head, values: dict) -> None:
            terms.update(values)
            w = getattr(head, "loss_weights", None) or {}
            weights.update({k: float(w.get(k, 1.0)) for k in values})

        if "det" in outputs:
            add(self.detection_head, self.detection_head.loss(outputs["det"], batch))
        if "pred" in outputs:
            add(
                self.prediction_head,
                self.prediction_head.loss(outputs["pred"], outputs["det"], batch),
            )
        if "occupancy" in outputs:
            add(self.occupancy_head, self.occupancy_head.loss(outputs["occupancy"], batch))
        if "flow" in outputs:
            add(self.flow_head, self.flow_head.loss(outputs["flow"], batch))
        if "plan" in outputs:
            planning_loss = _optional("planner", "planning_loss")
            values = planning_loss(outputs["plan"], batch, self.config)
            terms.update(values)
            weights.update({k: 1.0 for k in values})  # planning_loss weights its own terms
        ref = outputs["features"]
        total = ref.new_zeros(())
        for k, v in terms.items():
            total = total + weights[k] * v
        terms["total"] = total
        return terms

    @torch.no_grad()
    def detect(self, outputs: dict) -> list[dict]:
        """Per sample: ``boxes [K, 7]``, ``scores [K]``, ``labels [K]``, ``future [K, 6, 2]``
        (ego frame), from the detection and prediction heads."""
        if self.detection_head is None:
            raise RuntimeError("detect: this package has no detection head")
        dets = self.detection_head.decode(outputs["det"])
        if self.prediction_head is not None and "pred" in outputs:
            dets = self.prediction_head.decode(outputs["pred"], dets)
        return dets

    @torch.no_grad()
    def interpret(self, batch: dict) -> list[dict]:
        """Per sample the risk map, cost weights and plan of each vehicle (``riskmm.models.
        interpret``)."""
        fn = _optional("interpret", "interpret")
        if fn is None:
            raise RuntimeError("interpret: this package has no riskmm.models.interpret")
        return fn(self, batch)
