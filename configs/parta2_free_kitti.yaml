# Part-A2-free on KITTI, paper defaults (DESIGN.md §4): bin-based anchor-free proposals.
description: "Part-A2-free, KITTI, 3 classes, paper settings"
data:
  classes: [Car, Pedestrian, Cyclist]
  point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
  voxel_size: [0.05, 0.05, 0.1]        # grid 1408 x 1600 x 40
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: true
model:
  variant: free
  stage_one_only: false
  use_part_supervision: true
  backbone:
    input_channels: 3                  # §3.1.1: the mean of the point coordinates in a voxel
    encoder_channels: [16, 32, 64, 64]
    decoder_channels: [128, 128, 128, 128]
    decoder_fusion: concat
  point_head:
    multiclass_seg: true                # the class of each point's proposal
    focal_alpha: 0.25
    focal_gamma: 2.0
    gt_extra_width: [0.0, 0.0, 0.0]      # §3.1.2: every point outside a GT box is negative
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
    # §3.1.3: a proposal from "each point that is predicted as foreground" (seg score >= 0.5)
    train: {pre_max: 9000, post_max: 512, iou_threshold: 0.8, score_threshold: 0.5}
    test: {pre_max: 9000, post_max: 100, iou_threshold: 0.85, score_threshold: 0.5}
  roi_head:
    pool_size: [14, 14, 14]
    # §3.4: G (one SubM conv, 4 -> C) on the pooled part locations, concatenated with the
    # max-pooled features, sparse convs, 2x2x2 max-pool to 7^3 with 128 channels
    aggregation: paper
    merge_channels: [128, 128]
    post_pool_channels: [128, 128]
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
  # Paper §4.1 (Implementation details): "ADAM optimizer and a batch size 6 for 50 epochs",
  # cosine annealing from lr 0.001. The paper is silent on weight decay; the official
  # training (OpenPCDet PartA2.yaml, OPTIMIZER: adam_onecycle, WEIGHT_DECAY: 0.01) decays
  # the weights decoupled from the gradient (AdamW), and so do we: the L2 form (adam) made
  # stage II worse than its own proposals in this repo's runs (docs/engine.md).
  optimizer: adamw
  weight_decay: 0.01
  lr: 0.001
  schedule: cosine
  epochs: 50
  batch_size: 6
