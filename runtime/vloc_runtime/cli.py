"""``vloc-runtime``: the deployable pipelines, one module per subcommand under ``vloc_runtime.commands``."""

from __future__ import annotations

import sys

from vloc_runtime.subcommands import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("vloc_runtime.commands.info", "show the vloc metadata of an ONNX file and check it can be served"),
    "loop": ("vloc_runtime.commands.loop", "loop-closure queries over an image sequence with a Siamese embedding model"),
    "embed": ("vloc_runtime.commands.embed", "place embeddings (.npy + index CSV) of a folder of images with a Siamese model"),
    "detect": ("vloc_runtime.commands.detect", "run a detector over images; COCO-format predictions"),
    "segment": ("vloc_runtime.commands.segment", "semantic masks (and boxes) from a segmentation model"),
    "map": ("vloc_runtime.commands.map", "voxel-fused semantic point cloud (PLY) and top view from masks, depth and poses"),
    "pnp": ("vloc_runtime.commands.pnp", "UAV position from detected markers with solvePnP"),
    "calibrate": ("vloc_runtime.commands.calibrate", "camera calibration (Zhang + LM) from chessboard or ChArUco images"),
    "map-build": ("vloc_runtime.commands.map_build", "keyframe map (pose + Siamese embedding every LSR metres) of a learning flight"),
    "localize": ("vloc_runtime.commands.localize", "visual odometry corrected by Siamese loop closures against a keyframe map"),
}


def main(argv: list[str] | None = None) -> int:
    return dispatch("vloc-runtime", "Deployable vloc pipelines over exported ONNX models (numpy + OpenCV + onnxruntime).", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
