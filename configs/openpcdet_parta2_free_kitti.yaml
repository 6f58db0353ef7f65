# OpenPCDet's Part-A2-free (tools/cfgs/kitti_models/PartA2_free.yaml, MODEL.NAME PointRCNN, 3 classes)
# as a parta2 configuration: load its trained checkpoints with
#   parta2 convert --from openpcdet PartA2_free_7872.pth --config configs/openpcdet_parta2_free_kitti.yaml --out parta2_a2free.pt
# Note that this is OpenPCDet's model, not the paper's Part-A2-free: a residual point box
# coder instead of the bins, the anchor model's UNet, and stage II pooling the points' LiDAR
# coordinates instead of their part locations (DISABLE_PART). docs/openpcdet.md.
description: "OpenPCDet PartA2_free, KITTI, 3 classes: checkpoint-compatible architecture"
data:
  classes: [Car, Pedestrian, Cyclist]
  point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
  voxel_size: [0.05, 0.05, 0.1]
  max_points_per_voxel: 5
  max_voxels_train: 16000
  max_voxels_test: 40000
  fov_crop: true
model:
  variant: free
  backbone:
    input_channels: 4
    encoder_channels: [16, 32, 64, 64]
    decoder_channels: [64, 64, 32, 16]   # UNetV2 as in the anchor model (parta2 free: 128 x 4, concat)
    decoder_fusion: residual
  point_head:
    fc_channels: [128, 128]              # CLS_FC / PART_FC
    multiclass_seg: true                 # CLASS_AGNOSTIC: False
    gt_extra_width: [0.2, 0.2, 0.2]
  free_head:
    coder: residual                      # PointResidualCoder (parta2 free: the paper's bins)
    fc_channels: [128, 128]              # REG_FC
    smooth_l1_beta: 0.1111111111111111   # WeightedSmoothL1Loss
    mean_sizes:
      - {class_name: Car, size: [3.9, 1.6, 1.56]}
      - {class_name: Pedestrian, size: [0.8, 0.6, 1.73]}
      - {class_name: Cyclist, size: [1.76, 0.6, 1.73]}
  proposal:
    train: {pre_max: 9000, post_max: 512, iou_threshold: 0.8, score_threshold: 0.0}
    test: {pre_max: 9000, post_max: 100, iou_threshold: 0.85, score_threshold: 0.0}
  roi_head:
    pool_size: [12, 12, 12]
    pool_max_points_per_voxel: 128
    pooled_part: lidar_xyz               # DISABLE_PART: mean LiDAR xyz of the cell's points
    part_score_threshold: 0.0            # SEG_MASK_SCORE_THRESH
    aggregation: sparse_conv
    part_channels: [64, 64]
    feature_channels: [64, 64]
    merge_channels: []
    downsample: false
    post_pool_channels: []
    empty_rois: dummy_sites
    shared_fc: [256, 256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    fg_iou: 0.65
    score_type: iou
    score_threshold: 0.1
    nms_threshold: 0.1
    multiclass_nms: false
    max_detections: 500
    wrap_heading: false
  loss:
    point_box: 1.0                       # point_box_weight
train:
  optimizer: adamw
  weight_decay: 0.01
  lr: 0.003
  schedule: onecycle
  epochs: 80
  batch_size: 4
