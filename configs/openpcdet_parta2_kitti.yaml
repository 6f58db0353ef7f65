# OpenPCDet's Part-A2 (tools/cfgs/kitti_models/PartA2.yaml, the anchor model, 3 classes) as a
# parta2 configuration: load its trained checkpoints with
#   parta2 convert --from openpcdet PartA2_7940.pth --config configs/openpcdet_parta2_kitti.yaml --out parta2_a2.pt
# Every value is OpenPCDet's; where it departs from parta2's own defaults (the paper's) the
# comment says so. docs/openpcdet.md has the mapping and the equivalence tests.
description: "OpenPCDet PartA2 (anchor), KITTI, 3 classes: checkpoint-compatible architecture"
data:
  classes: [Car, Pedestrian, Cyclist]
  point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
  voxel_size: [0.05, 0.05, 0.1]
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: true
model:
  variant: anchor
  backbone:
    input_channels: 4                  # mean x, y, z, intensity (parta2 default 3: the paper's)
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
    gt_extra_width: [0.2, 0.2, 0.2]
  anchor_head:
    align_center: false                # anchors spread edge to edge (parta2 default: cell centres)
    dir_offset: 0.78539                # DIR_OFFSET as written in PartA2.yaml, not pi/4
    anchors:
      - {class_name: Car, size: [3.9, 1.6, 1.56], bottom_z: -1.78, rotations: [0.0, 1.57], matched_threshold: 0.6, unmatched_threshold: 0.45}
      - {class_name: Pedestrian, size: [0.8, 0.6, 1.73], bottom_z: -1.78, rotations: [0.0, 1.57], matched_threshold: 0.5, unmatched_threshold: 0.35}
      - {class_name: Cyclist, size: [1.76, 0.6, 1.73], bottom_z: -1.78, rotations: [0.0, 1.57], matched_threshold: 0.5, unmatched_threshold: 0.35}
  proposal:
    train: {pre_max: 9000, post_max: 512, iou_threshold: 0.8}
    test: {pre_max: 1024, post_max: 100, iou_threshold: 0.7}
  roi_head:
    pool_size: [12, 12, 12]            # PartA2FCHead ROI_AWARE_POOL (parta2 default 14)
    pool_max_points_per_voxel: 128
    aggregation: sparse_conv           # conv_part 4->64->64, conv_rpn 16->64->64, concatenated
    part_channels: [64, 64]
    feature_channels: [64, 64]
    merge_channels: []                 # no merge convs, no 2x2x2 pool: flattened at 12^3
    downsample: false
    post_pool_channels: []
    empty_rois: dummy_sites            # fewer than 3 occupied cells: one zero site per RoI
    shared_fc: [256, 256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    part_score_threshold: 0.3
    fg_iou: 0.65                       # REG_FG_THRESH
    score_type: iou
    score_threshold: 0.1
    nms_threshold: 0.1
    multiclass_nms: false              # class-agnostic final NMS (parta2 default: per class)
    max_detections: 500
    wrap_heading: false                # refined headings as decoded, not wrapped into [-pi, pi)
train:
  optimizer: adamw
  weight_decay: 0.01
  lr: 0.01
  schedule: onecycle
  epochs: 80
  batch_size: 4
