# Part-A2-anchor on KITTI, paper defaults (DESIGN.md §4; OpenPCDet PartA2.yaml where the paper is silent).
description: "Part-A2-anchor, KITTI, 3 classes, paper settings"
data:
  classes: [Car, Pedestrian, Cyclist]
  point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
  voxel_size: [0.05, 0.05, 0.1]        # grid 1408 x 1600 x 40
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: true
model:
  variant: anchor
  stage_one_only: false
  use_part_supervision: true
  backbone:
    input_channels: 3                  # §3.1.1: the mean of the point coordinates in a voxel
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
    # CPU only (bf16_autocast is ignored on CUDA): the 2D RPN in bf16 where the CPU has native
    # bf16 (AMX / AVX512-bf16, checked when the model is built: "auto"), float32 elsewhere.
    # On this project's 2-core AMX CPU (bench_detector): inference 1599 -> 693 ms/frame,
    # training 5.9 -> 2.9 s/frame, the same AP within noise on the demo model; on an AMD
    # Zen 2 (AVX2 only) emulated bf16 made the RPN 29 s instead of 1.8 s, so "auto" keeps it
    # float32 there, and channels-last with it (float32 channels-last on the Zen 2: forward
    # 10 % faster, training backward 35-50 % slower; benchmarks/RESULTS.md).
    channels_last: auto
    bf16_autocast: auto
    # Recompute the RPN blocks in the backward pass: peak training memory 3.2 -> 2.6 GB for
    # ~10 % more time per step (3.1 s/frame). Set false where memory is plentiful.
    checkpoint: true
  point_head:
    focal_alpha: 0.25
    focal_gamma: 2.0
    gt_extra_width: [0.0, 0.0, 0.0]      # §3.1.2: every point outside a GT box is negative
  anchor_head:
    # §3.1.3: (l, w, h) 3.9 x 1.6 x 1.56 cars, 0.8 x 0.6 x 1.7 pedestrians, 1.7 x 0.6 x 1.7 cyclists
    # (OpenPCDet: 0.8 x 0.6 x 1.73, 1.76 x 0.6 x 1.73); bottom at -1.78 m (paper silent)
    anchors:
      - {class_name: Car, size: [3.9, 1.6, 1.56], bottom_z: -1.78, rotations: [0.0, 1.5707963], matched_threshold: 0.6, unmatched_threshold: 0.45}
      - {class_name: Pedestrian, size: [0.8, 0.6, 1.7], bottom_z: -1.78, rotations: [0.0, 1.5707963], matched_threshold: 0.5, unmatched_threshold: 0.35}
      - {class_name: Cyclist, size: [1.7, 0.6, 1.7], bottom_z: -1.78, rotations: [0.0, 1.5707963], matched_threshold: 0.5, unmatched_threshold: 0.35}
    iou_type: axis_aligned
  proposal:
    train: {pre_max: 9000, post_max: 512, iou_threshold: 0.8}
    test: {pre_max: 9000, post_max: 100, iou_threshold: 0.7}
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
    rpn_cls: 1.0
    rpn_box: 2.0          # lambda
    rpn_dir: 0.1          # beta inside L_box (effective 0.2)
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
