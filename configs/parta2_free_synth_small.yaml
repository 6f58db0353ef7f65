# Part-A2-free, small synthetic world for CPU tests and the demo: the paper architecture
# (same channels, same heads) on a smaller grid. Derived from parta2_free_kitti.yaml (DESIGN.md §4): bin-based anchor-free proposals.
description: "Part-A2-free, small synthetic grid (CPU), paper architecture"
data:
  classes: [Car, Pedestrian, Cyclist]
  point_cloud_range: [0.0, -20.0, -3.0, 40.0, 20.0, 1.0]
  voxel_size: [0.1, 0.1, 0.1]          # grid 400 x 400 x 40 (z stays 40: BEV height 2); BEV 50 x 50, 0.8 m cells
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: true
model:
  bn_momentum: 0.1                     # short CPU runs: running stats settle faster
  variant: free
  stage_one_only: false
  use_part_supervision: true
  backbone:
    input_channels: 4                  # mean x, y, z + intensity (OpenPCDet; the paper: x, y, z)
    encoder_channels: [16, 32, 64, 64]
    decoder_channels: [128, 128, 128, 128]
    decoder_fusion: concat
  point_head:
    multiclass_seg: true                # the class of each point's proposal
    focal_alpha: 0.25
    focal_gamma: 2.0
    gt_extra_width: [0.2, 0.2, 0.2]      # OpenPCDet's ignore band (the paper: none)
  free_head:
    fc_channels: [256, 256]
    loc_scope: 3.0                      # S
    loc_bin_size: 0.5                   # delta
    num_heading_bins: 12
    mean_sizes:
      - {class_name: Car, size: [3.9, 1.6, 1.56]}
      - {class_name: Pedestrian, size: [0.8, 0.6, 1.73]}
      - {class_name: Cyclist, size: [1.76, 0.6, 1.73]}
  proposal:
    # candidates from every point ranked by score (the free variant's default keeps only the
    # predicted foreground, score >= 0.5, as the paper): the ablation's free figures were
    # measured with this
    train: {pre_max: 9000, post_max: 512, iou_threshold: 0.8, score_threshold: 0.0}
    test: {pre_max: 9000, post_max: 100, iou_threshold: 0.85, score_threshold: 0.0}
  roi_head:
    pool_size: [14, 14, 14]
    # the two-branch head (mmdetection3d's; the paper's G-then-concat head is the default,
    # see the KITTI configs): every figure of these CPU configs was measured with it
    aggregation: sparse_conv
    post_pool_channels: [128, 256]
    roi_per_image: 128
    fg_fraction: 0.5
    fg_iou: 0.55
    score_type: iou
    score_threshold: 0.1
    nms_threshold: 0.01
    max_detections: 100
  loss:
    seg: 1.0
    part: 1.0
    point_box: 2.0        # lambda
train:
  optimizer: adam
  lr: 0.003
  schedule: cosine
  epochs: 20
  batch_size: 2
  num_workers: 0
