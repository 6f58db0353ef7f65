# Part-A2-anchor for `parta2 demo` / `make demo`: Car only, on the small synthetic grid, sized
# so that synthesis + training + evaluation fit in 15 minutes on a 2-core CPU. The paper
# architecture (channels, heads, RoI-aware pooling 14^3, sparse part aggregation) with these
# budget choices, all for speed on a short run:
#   - one class (Car: the class the demo reports), so one anchor size and class-agnostic heads;
#   - batch 1 per training process: `parta2 demo` trains in 2 processes of 1 thread on a CPU
#     with 2 or more cores (parta2/engine/launch.py), so its 3 epochs are 360 steps of 2
#     frames (`parta2 train` in one process: 720 steps of 1);
#   - `parta2 demo` adds model.sparse_gemm=auto (parta2/engine/demo.py; `parta2 train` with
#     this config keeps float32): bf16 GEMM operands (float32 sums) in the sparse
#     convolutions where the CPU has native bf16: in two 1-thread processes 0.84 s per
#     frame against 1.26 in float32 (and 1.85 for one 2-thread float32 process; AMD Zen 5,
#     benchmarks/bench_train_layout.py). It learnt less per frame in two paired runs (Car 3D
#     AP 41.8 vs 48.9 and 39.1 vs 49.8) and more in a third (52.3 vs 37.6): `parta2 demo
#     --sparse-gemm float32` takes 1.5x the training time, past the 15 minutes
#     (docs/synthetic-data.md);
#   - 64 training RoIs per frame (of 256 proposals), shared FC 256 x 3 (OpenPCDet's
#     PartA2 width; DESIGN.md's 512 x 3 doubles the largest weight matrix);
#   - two jittered copies of every GT box as extra stage-II training RoIs (so stage II learns
#     from the first step, before stage I proposes well; roi_head.jittered_gt_rois);
#   - lr 0.003 with a 20-step warm-up, cosine to 0 over the run;
#   - its dataset labels only the cars centred in its point cloud range (40 x 40 m; the
#     farther ones are DontCare: `parta2 demo` passes the range to the synthesis);
#   - the paper's augmentation: global rotation +-pi/4, flip, scaling. The synthetic world
#     puts roads and parked cars at any angle, so rotation and flip no longer teach wrong
#     headings: without the flip the demo gave 31.9 against 45.3 with it (one run each,
#     docs/synthetic-data.md). (On the earlier world, where every car drove along one road,
#     the demo had both off: rotation + flip gave 4.8, neither 52.7.)
#   - AdamW (weight decay 0.01 decoupled from the gradient, as OpenPCDet's adam_onecycle)
#     instead of Adam with the same decay as an L2 term (rescaled by Adam per weight): with
#     the L2 term stage II left its proposals worse than it found them in 720 steps.
#   - the paper's part locations (point_head.part_frame: box). `axis` (the heading modulo pi)
#     learns them on this world (part error x 0.21-0.23 against 0.29-0.31) but not more AP:
#     53.1 / 55.7 / 49.3 and 34.4 (the first seed again with its targets rounded otherwise)
#     against 41.8 / 55.9 / 48.6 (Zen 5, the demo's dataset; docs/synthetic-data.md);
#   - each RoI pooled in a box 1.6 m longer, 0.8 m wider and 0.8 m taller than itself
#     (roi_head.pool_extra_width; the paper pools in the RoI itself): stage II then sees the
#     ground under the car and the points of a car sticking out of its proposal.
#   Measured on the earlier world, Car 3D AP R40 mod. on the demo's val split (one run each
#   unless stated; labels to 70 m): rotation + flip + Adam 4.8; flip + Adam 25.9 and 32.4;
#   flip + AdamW 30.8; neither + Adam 40.3; neither + AdamW 52.7, 48.3 and 55.4 (seeds 0, 1);
#   + pooling box enlarged by [0.8, 0.4, 0.4] 59.1 / 64.6, [1.2, 0.6, 0.6] 62.0 (seed 0),
#   [1.6, 0.8, 0.8] 65.2 (`make demo`), 67.2 / 64.3, [2.4, 1.2, 1.2] 66.0 (seed 0);
#   docs/engine.md, "What limits the demo's AP". On the varied world this config gave 45.3
#   (AMD Zen 2), 30.8 and 42.3 (AMD Zen 5, seeds 0 and 1), and 60.9 / 66.7 with
#   train.epochs=6 (`parta2 demo --epochs 6`, twice the time; docs/synthetic-data.md); with
#   retro-reflectors on the cars 41.7 (one process), then in 2 processes 41.8 with bf16
#   GEMMs (the demo: 11.0 and 14.3 minutes) and 48.9 in float32 (17.4 minutes; Zen 5, seed 0);
#   with the sparse convolutions' forward in two halves (other rounding) 52.3 in 9.8 minutes,
#   and float32 GEMMs then 37.6 in 16.0: a third pair, the first won by bf16.
#   The RPN stays float32: under bf16 autocast (model.rpn.bf16_autocast) its steps were 12 %
#   shorter, and 4 epochs then gave 40.9 in 12.4 minutes (docs/synthetic-data.md).
#   (roi_head.fc_norm: false with dropout 0 learnt stage-II refinement faster on frozen stage-I
#   features, docs/model-stage-two.md, but the whole demo with it gave 22.9 vs 25.9 with the
#   old recipe: within the run-to-run spread, so the paper's head stays here.)
# Derived from parta2_anchor_synth_small.yaml (which keeps the 3 classes and paper defaults).
description: "Part-A2-anchor, Car only, small synthetic grid (CPU demo budget)"
data:
  classes: [Car]
  point_cloud_range: [0.0, -20.0, -3.0, 40.0, 20.0, 1.0]
  voxel_size: [0.1, 0.1, 0.1]          # grid 400 x 400 x 40; BEV 50 x 50, 0.8 m cells
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: true
  augment:
    rotation: true
    flip: true
  sampler:
    sample_groups: {Car: 15}
model:
  bn_momentum: 0.1
  variant: anchor
  stage_one_only: false
  use_part_supervision: true
  backbone:
    input_channels: 4                  # mean x, y, z + intensity (OpenPCDet; the paper: x, y, z)
    encoder_channels: [16, 32, 64, 64]
    decoder_channels: [64, 64, 32, 16]
    decoder_fusion: residual
    bev_channels: 128
    bev_height: 2
  rpn:
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_strides: [1, 2]
    num_upsample_filters: [256, 256]
  point_head:
    focal_alpha: 0.25
    focal_gamma: 2.0
    gt_extra_width: [0.2, 0.2, 0.2]      # OpenPCDet's ignore band (the paper: none)
  anchor_head:
    anchors:
      - {class_name: Car, size: [3.9, 1.6, 1.56], bottom_z: -1.78, rotations: [0.0, 1.5707963], matched_threshold: 0.6, unmatched_threshold: 0.45}
    iou_type: axis_aligned
  proposal:
    train: {pre_max: 9000, post_max: 256, iou_threshold: 0.8}
    test: {pre_max: 9000, post_max: 100, iou_threshold: 0.7}
  roi_head:
    pool_size: [14, 14, 14]
    pool_extra_width: [1.6, 0.8, 0.8]
    aggregation: sparse_conv           # the two-branch head every demo figure was measured with
    post_pool_channels: [128, 256]
    roi_per_image: 64
    fg_fraction: 0.5
    fg_iou: 0.55
    jittered_gt_rois: 2
    shared_fc: [256, 256, 256]
    score_type: iou
    score_threshold: 0.1
    nms_threshold: 0.01
    max_detections: 100
  loss:
    seg: 1.0
    part: 1.0
    rpn_cls: 1.0
    rpn_box: 2.0
    rpn_dir: 0.1
train:
  optimizer: adamw
  lr: 0.003
  schedule: cosine
  warmup_steps: 20
  epochs: 3
  batch_size: 1
  num_workers: 0
  eval_split: ""
  log_every: 16
