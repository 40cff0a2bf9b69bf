# The CPU demo: ~10 minutes of training for both stages on 2 cores (riskmm demo).
# Budget: one stage-1 optimiser step (forward + backward + AdamW) on a batch of 2 <= 0.6 s median
# with torch.set_num_threads(2), ~7k points per cloud (16 beams x 512 azimuths), 4 agents x 2
# frames. Why these numbers (measured with benches/model.py; see benches/RESULTS.md "model"):
# - 0.8 m pillars and a backbone output at stride 2 give the 1.6 m fusion / target grid
#   (88 x 50 cells over the evaluation range); 0.4 m pillars cost ~4x the step time.
# - 2 history frames (1 s) instead of 5: temporal fusion still has a past frame to attend to, and
#   every frame is a full backbone pass (the backbone is ~45% of the step).
# - C = 32 channels: small-channel convolutions are memory-bound here (~15 GFLOP/s).
# - Backbone 1 extra conv per block (OpenCOOD's 3/5/8), widths 32/64/64, 32 upsampled channels
#   each: measured on one thread (CPU time per step, the load-robust figure on this shared
#   machine) 0.73 s with [1, 2, 2] and full-grid temporal attention, 0.62 s with [1, 1, 1] and the
#   temporal MHSA at stride 2 (3.2 m; its output is upsampled and added to the 1.6 m latest
#   frame), 0.58 s with [0, 1, 1]. Two threads run ~1.6x faster when the machine is quiet
#   (0.58 s CPU -> 0.37 s wall), so [1, 1, 1] with temporal_downsample 2 (~0.4 s) leaves room for
#   denser real clouds while keeping a conv per block. On a loaded machine set
#   OMP_WAIT_POLICY=PASSIVE (two spinning OpenMP threads measured 4.8 s a step at load 5,
#   sleeping ones 0.9 s).
# - compression_ratio 2 at float16 (the defaults): 16 x 50 x 88 x 16 bit = 1.13 Mbit per agent
#   per frame.
# - model.project_first: every agent's points are moved into the ego frame before the pillars
#   (OpenCOOD's proj_first), so no feature is resampled by the warp: at 1.6 m cells bilinear
#   resampling blurs the other agents' features by up to a cell. Measured on the demo set (30
#   scenes, 126 test samples, one seed each, so differences of ~0.03 are within run-to-run noise):
#   after 300 stage-1 steps AP@0.5 / EPA projected 0.256 / 0.017, warped 0.246 / 0.004, ego_only
#   0.220 / -0.038; after 200 more stage-2 steps projected 0.284 / 0.006, ego_only 0.205 / -0.073
#   (one thread), while the warped full demo had ended at 0.205 / -0.064 against ego_only's
#   0.240 / -0.031. The paper config keeps the warp (its 0.4 m grid blurs less).
data:
  history: 2
  voxel_size: [0.8, 0.8, 12.0]
  bev_resolution: 1.6
  map_resolution: 3.2
model:
  channels: 32
  pfn_channels: 32
  backbone_layers: [1, 1, 1]
  backbone_strides: [2, 2, 2]
  backbone_channels: [32, 64, 64]
  upsample_strides: [1, 2, 4]
  upsample_channels: [32, 32, 32]
  backbone_out_stride: 2
  temporal_heads: 4
  temporal_downsample: 2
  fusion_heads: 4
  project_first: true
  map_channels: 32
  map_heads: 4
  risk_heads: 4
  cost_hidden: 64
  # Issue 15's levers (what made the planner read the risk map; benches/RESULTS.md "planner
  # levers" has the measurements): the route command, the residual cost parametrisation, the
  # risk feature through the attention alone, where the map looks (geometry), and a weak
  # supervision of W_r by the conflict cells. The paper config keeps them all off.
  route_command: true
  # Issue 20 (chosen on the validate split; benches/RESULTS.md "planner levers"): the MPC plans
  # along each vehicle's lane route (its state s, l, φ in the route's Frenet frame; the turn is
  # in the route, not in the linearised dynamics), and the occupancy / flow heads train with the
  # perception in stage 1, so that stage 2 (on the frozen perception) trains the planning stage
  # alone: every planner row then affords three seeds.
  plan_frame: route
  occupancy_stage: 1
  # ... and every planner (the CNNs too) reads each vehicle's acceleration beside its speed.
  accel_input: true
  cost_param: residual
  risk_feature: attention
  risk_geometry: true
  risk_supervision: 0.1
train:
  steps_stage1: 300
  steps_stage2: 600
  # Stage 2 on the frozen stage-1 perception, F_p of every sample computed once: the paper's
  # Table II compares planners on one perception, and a stage-2 step then costs the planning
  # stage alone.
  freeze_perception: true
  feature_cache: true
  batch_size: 2
  lr: 2.0e-3
  # Stage 2 (the planning stage alone, on the frozen perception) at twice stage 1's peak: on the
  # validate split 600 steps at 4e-3 came within 0.03 m of 1200 at 2e-3, at half the time.
  lr_stage2: 4.0e-3
  checkpoint_every: 100
  in_memory: true
  num_workers: 0
