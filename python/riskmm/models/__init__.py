"""The RiskMM model (paper Sec. III; DESIGN §6): one module per stage, composed by
:class:`RiskMM`. This file is a plain list of re-exports."""
# ruff: noqa: F401

from riskmm.models.backbone import BEVBackbone
from riskmm.models.compression import Compression
from riskmm.models.fusion import build_fusion
from riskmm.models.map_encoder import MapEncoder
from riskmm.models.pillars import PillarVFE
from riskmm.models.riskmm import RiskMM
from riskmm.models.temporal_fusion import TemporalFusion
from riskmm.models.warp import warp_to_ego
