"""The BOP benchmark's file formats, read and written (no sim): datasets (scene_camera,
scene_gt, scene_gt_info, depth PNGs, masks, PLY models, models_info, test targets), pose
results (CSV) and 2D detections (JSON with RLE masks), and the checks that tell a user which
unit or frame mistake their data likely holds (`perception.bop.dataset`); BOP's symmetries
(`models`), its scores (`scores`: recall, AR) and a results file as a lookup (`replay`).

The format is bop_toolkit's (docs/bop_datasets_format.md there): millimetres for models and
translations, OpenCV camera axes, rotations row-major, depth PNGs uint16 times `depth_scale`
in mm. Inside boxgrasp everything is metres; the conversion happens here and nowhere else.
"""

from perception.bop.dataset import BopDataset, BopImage, BopInstance
from perception.bop.formats import (
    BopFormatError,
    DetectionRow,
    PoseRow,
    decode_rle,
    encode_rle,
    gt_entry,
    gt_pose,
    read_depth,
    read_detections,
    read_json,
    read_mask,
    read_ply,
    read_results,
    read_rgb,
    write_depth,
    write_detections,
    write_json,
    write_mask,
    write_ply,
    write_results,
    write_rgb,
)
from perception.bop.models import model_info, symmetry_transforms
from perception.bop.replay import ResultsReplay
from perception.bop.scores import average_recall, bop_scores, recall_curve

__all__ = [
    "BopDataset",
    "BopImage",
    "BopInstance",
    "ResultsReplay",
    "average_recall",
    "bop_scores",
    "model_info",
    "recall_curve",
    "symmetry_transforms",
    "BopFormatError",
    "DetectionRow",
    "PoseRow",
    "decode_rle",
    "encode_rle",
    "gt_entry",
    "gt_pose",
    "read_depth",
    "read_detections",
    "read_json",
    "read_mask",
    "read_ply",
    "read_results",
    "read_rgb",
    "write_depth",
    "write_detections",
    "write_json",
    "write_mask",
    "write_ply",
    "write_results",
    "write_rgb",
]
