"""mfjax.sensors: the camera range view, LiDAR, perception labels and sensor damage, in pure JAX.

See README.md in this folder for the module layout.
"""

from mfjax.sensors.bev_labels import bev_semantic_map, vehicle_boxes, vehicle_targets
from mfjax.sensors.camera import CameraFrame, camera_rays, downsample_labels, render_camera, scene_primitives
from mfjax.sensors.conditions import (DAYLIGHT_NAMES, NUM_CONDITIONS, WEATHER_NAMES, Conditions, conditions_table,
                                      make_conditions, sample_conditions, select_conditions)
from mfjax.sensors.damage import DAMAGE_MODES, damage_frame, damage_inputs, mask_patches, masked_patch_count, token_keep
from mfjax.sensors.lidar import LidarScan, LidarScanConfig, default_scan, lidar_bev, scan_lidar
from mfjax.sensors.observe import (LabelsToInfo, SensorConfig, SensorFrame, make_observation_fn, make_sensor_fn,
                                   model_inputs, render_frame, to_model_batch)
from mfjax.sensors.scene import Boxes, Cylinders, GroundMap, LightHeads, Scene, flat_ground

__all__ = [
    "Boxes", "CameraFrame", "DAMAGE_MODES", "damage_frame", "damage_inputs", "token_keep", "Conditions", "Cylinders", "DAYLIGHT_NAMES", "GroundMap", "LabelsToInfo", "LidarScan",
    "LidarScanConfig", "LightHeads", "NUM_CONDITIONS", "Scene", "SensorConfig", "SensorFrame", "WEATHER_NAMES",
    "bev_semantic_map", "camera_rays", "conditions_table", "default_scan", "downsample_labels", "flat_ground",
    "lidar_bev", "make_conditions", "make_observation_fn", "make_sensor_fn", "mask_patches", "masked_patch_count",
    "model_inputs", "render_camera", "render_frame", "sample_conditions", "scan_lidar", "scene_primitives",
    "select_conditions", "to_model_batch", "vehicle_boxes", "vehicle_targets",
]
