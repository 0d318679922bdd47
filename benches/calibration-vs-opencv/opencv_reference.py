#!/usr/bin/env python3
"""OpenCV's answer on the committed real chessboard photographs, as the reference the Rust
detector and calibration are measured against (tests/real_photographs.rs in calibration/).

Test-only: OpenCV is never a dependency of the product. Run from the repository root:

    pip install opencv-python-headless==5.1.0 numpy
    python3 benches/calibration-vs-opencv/opencv_reference.py \
        calibration/tests/data/opencv-samples > calibration/tests/data/opencv-samples/opencv_reference.json

For each image: cv2.findChessboardCorners (9x6, default flags) then cv2.cornerSubPix with
OpenCV's tutorial settings (11x11 window, i.e. half-size 5, 30 iterations or 0.001 px);
for each camera (left*, right*): cv2.calibrateCamera with its default model (fx, fy, cx, cy,
k1, k2, p1, p2, k3), square size 1 (intrinsics do not depend on it).
"""

import glob
import json
import os
import sys

import cv2
import numpy as np

PATTERN = (9, 6)
SUBPIX_WINDOW = (5, 5)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)


def main(folder):
    board = np.zeros((PATTERN[0] * PATTERN[1], 3), np.float32)
    board[:, :2] = np.mgrid[0 : PATTERN[0], 0 : PATTERN[1]].T.reshape(-1, 2)
    out = {
        "opencv_version": cv2.__version__,
        "pattern": f"{PATTERN[0]}x{PATTERN[1]}",
        "subpix_window": list(SUBPIX_WINDOW),
        "images": {},
        "cameras": {},
    }
    for camera in ("left", "right"):
        paths = sorted(glob.glob(os.path.join(folder, f"{camera}*.jpg")))
        object_points, image_points, names, size = [], [], [], None
        for path in paths:
            gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
            size = gray.shape[::-1]
            found, corners = cv2.findChessboardCorners(gray, PATTERN)
            name = os.path.basename(path)
            if not found:
                out["images"][name] = {"found": False}
                continue
            corners = cv2.cornerSubPix(gray, corners, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA)
            out["images"][name] = {
                "found": True,
                "corners": [[float(x), float(y)] for x, y in corners.reshape(-1, 2)],
            }
            object_points.append(board)
            image_points.append(corners)
            names.append(name)
        if len(names) < 3:
            continue
        rms, matrix, dist, rvecs, tvecs = cv2.calibrateCamera(
            object_points, image_points, size, None, None
        )
        per_view = []
        for obj, img, r, t in zip(object_points, image_points, rvecs, tvecs):
            projected, _ = cv2.projectPoints(obj, r, t, matrix, dist)
            residual = projected.reshape(-1, 2) - img.reshape(-1, 2)
            per_view.append(float(np.sqrt((residual**2).sum(axis=1).mean())))
        out["cameras"][camera] = {
            "images": names,
            "width": size[0],
            "height": size[1],
            "fx": float(matrix[0, 0]),
            "fy": float(matrix[1, 1]),
            "cx": float(matrix[0, 2]),
            "cy": float(matrix[1, 2]),
            "dist": [float(d) for d in dist.ravel()[:5]],
            "rms_px": float(rms),
            "per_view_rms_px": per_view,
        }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "calibration/tests/data/opencv-samples")
