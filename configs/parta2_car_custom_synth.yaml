# Part-A2-anchor, Car only, on the camera-free layout (data.format: custom): the demo config
# (parta2_car_synth_demo.yaml, whose comments give the reasons for its budget choices) with
# the data section of a LiDAR-only dataset — no camera, so no FOV crop; the labelled types
# that are not targets listed as ignore_classes (a label class in neither list is an error).
# Data: `parta2 synth --format custom` (points/, labels/, ImageSets/). For your own sensor set
# point_dims (values per .bin point; nuScenes .pcd.bin 5) and intensity_max (its full-scale
# intensity, e.g. 255), the anchor size / bottom_z for your classes and sensor height, and
# point_cloud_range (README, "Your own LiDAR data").
description: "Part-A2-anchor, Car only, camera-free layout, small synthetic grid (CPU budget)"
data:
  format: custom
  classes: [Car]
  ignore_classes: [Van, Truck, Pedestrian, Cyclist]
  point_dims: null                     # .npy points say it themselves; .bin: give the count
  intensity_max: 1.0                   # the synthetic sensor's intensities are 0-1 (KITTI's scale)
  point_cloud_range: [0.0, -20.0, -3.0, 40.0, 20.0, 1.0]
  voxel_size: [0.1, 0.1, 0.1]          # grid 400 x 400 x 40; BEV 50 x 50, 0.8 m cells
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: false
  augment:
    rotation: false
    flip: false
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
