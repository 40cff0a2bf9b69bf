# The paper's settings (RiskMM, RA-L 2025, Sec. IV "Implementation details"), with the
# PointPillars / OpenCOOD backbone the paper builds on. Not CPU-fast: meant for a GPU.
# - Evaluation range x in [-70.4, 70.4], y in [-40, 40] m; communication range 50 m.
# - History 2 s at 2 Hz (5 frames), future 3 s at 2 Hz (6 steps).
# - 0.4 m pillars, backbone [3, 5, 8] x [64, 128, 256] (OpenCOOD point_pillar), output at
#   stride 2 = 0.8 m: the fusion, head and target grid.
# - C = 64 (OpenCOOD's PointPillars width), 8 heads (8 channels each) in the temporal, fusion, map
#   and risk attention; compression r = 2 at float16: 32 x 100 x 176 x 16 bit = 9.0 Mbit per
#   agent per frame. One CPU step of batch 2 takes minutes (benches/RESULTS.md "model").
# - AdamW, weight decay 0.01, cosine annealing from 2e-4 to 0.05x.
data:
  history: 5
  voxel_size: [0.4, 0.4, 12.0]
  bev_resolution: 0.8
  map_resolution: 1.6
model:
  channels: 64
  pfn_channels: 64
  backbone_layers: [3, 5, 8]
  backbone_strides: [2, 2, 2]
  backbone_channels: [64, 128, 256]
  upsample_strides: [1, 2, 4]
  upsample_channels: [128, 128, 128]
  backbone_out_stride: 2
  temporal_heads: 8
  temporal_downsample: 1
  compression_ratio: 2
  fusion: riskmm
  fusion_heads: 8
  map_channels: 64
  map_heads: 8
  risk_heads: 8
  cost_hidden: 128
train:
  steps_stage1: 20000
  steps_stage2: 20000
  batch_size: 2
  lr: 2.0e-4
  lr_min_ratio: 0.05
  weight_decay: 0.01
  checkpoint_every: 500
