# The CPU demo: ~10 minutes of training for both stages on 2 cores (riskmm demo).
# Why these numbers (measured on the 2-core machine; see benches/RESULTS.md "model"):
# - 0.8 m pillars and a backbone output at stride 2 give the 1.6 m fusion / target grid
#   (88 x 50 cells over the evaluation range); 0.4 m pillars cost ~4x the step time.
# - 2 history frames (1 s) instead of 5: temporal fusion still has a past frame to attend to.
# - C = 32 channels: small-channel convolutions are memory-bound here (~15 GFLOP/s).
data:
  history: 2
  voxel_size: [0.8, 0.8, 12.0]
  bev_resolution: 1.6
  map_resolution: 3.2
model:
  channels: 32
  pfn_channels: 32
  backbone_layers: [1, 2, 2]
  backbone_strides: [2, 2, 2]
  backbone_channels: [32, 64, 64]
  upsample_strides: [1, 2, 4]
  upsample_channels: [32, 32, 32]
  backbone_out_stride: 2
  temporal_heads: 4
  temporal_downsample: 1
  fusion_heads: 4
  map_channels: 32
  map_heads: 4
  risk_heads: 4
  cost_hidden: 64
train:
  steps_stage1: 300
  steps_stage2: 300
  batch_size: 2
  lr: 2.0e-3
  checkpoint_every: 100
  in_memory: true
  num_workers: 0
