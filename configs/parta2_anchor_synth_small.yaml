# Part-A2-anchor, small synthetic world for CPU tests and the demo: the paper architecture
# (same channels, same heads) on a smaller grid. Derived from parta2_anchor_kitti.yaml (DESIGN.md §4; OpenPCDet PartA2.yaml where the paper is silent).
description: "Part-A2-anchor, small synthetic grid (CPU), paper architecture"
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
  variant: anchor
  stage_one_only: false
  use_part_supervision: true
  backbone:
    input_channels: 4                  # mean x, y, z + intensity (OpenPCDet; the paper: x, y, z)
    encoder_channels: [16, 32, 64, 64]
    decoder_channels: [64, 64, 32, 16]
    decoder_fusion: residual
    bev_channels: 128                  # x height 2 = 256 BEV channels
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
      - {class_name: Pedestrian, size: [0.8, 0.6, 1.73], bottom_z: -1.78, rotations: [0.0, 1.5707963], matched_threshold: 0.5, unmatched_threshold: 0.35}
      - {class_name: Cyclist, size: [1.76, 0.6, 1.73], bottom_z: -1.78, rotations: [0.0, 1.5707963], matched_threshold: 0.5, unmatched_threshold: 0.35}
    iou_type: axis_aligned
  proposal:
    train: {pre_max: 9000, post_max: 512, iou_threshold: 0.8}
    test: {pre_max: 9000, post_max: 100, iou_threshold: 0.7}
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
    rpn_cls: 1.0
    rpn_box: 2.0          # lambda
    rpn_dir: 0.1          # beta inside L_box (effective 0.2)
train:
  optimizer: adam
  lr: 0.003
  schedule: cosine
  epochs: 20
  batch_size: 2
  num_workers: 0
