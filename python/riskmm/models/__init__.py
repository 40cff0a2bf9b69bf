"""The RiskMM model (paper Sec. III; DESIGN §6): one module per stage, composed by
:class:`RiskMM`. This file is a plain list of re-exports (one block per module)."""
# ruff: noqa: F401

from riskmm.models.backbone import BEVBackbone
from riskmm.models.baselines import CNNPlanner, ModularPlanner
from riskmm.models.compression import Compression
from riskmm.models.cost_map import CostMap
from riskmm.models.detection_head import DetectionHead
from riskmm.models.fusion import build_fusion
from riskmm.models.interpret import interpret
from riskmm.models.map_encoder import MapEncoder
from riskmm.models.occupancy_head import FlowHead, OccupancyHead
from riskmm.models.pillars import PillarVFE
from riskmm.models.planner import MPCPlanner, planning_loss
from riskmm.models.prediction_head import PredictionHead
from riskmm.models.risk_map import RiskMap
from riskmm.models.riskmm import RiskMM, build_planner
from riskmm.models.temporal_fusion import TemporalFusion
from riskmm.models.warp import warp_to_ego


def build_model(cfg) -> RiskMM:
    """The model a :class:`riskmm.config.Config` names: :class:`RiskMM` (``model.fusion`` and
    ``model.planner`` pick the variants)."""
    return RiskMM(cfg.model, cfg.data)
