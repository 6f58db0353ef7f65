"""parta2.ops"""
from parta2.ops.roiaware_pool3d import RoIPoolResult, roi_point_pairs, roiaware_pool3d  # noqa: F401
from parta2.ops.voxelize import VoxelizeResult, voxel_centers, voxelize  # noqa: F401
