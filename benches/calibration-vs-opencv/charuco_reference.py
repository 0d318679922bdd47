#!/usr/bin/env python3
"""OpenCV's answer on the committed ChArUco photographs, as the reference the Rust ChArUco
detector and calibration are measured against (tests/charuco_photographs.rs in calibration/).

Test-only: OpenCV is never a dependency of the product. Run from the repository root:

    pip install opencv-python-headless==5.1.0 numpy
    python3 benches/calibration-vs-opencv/charuco_reference.py \
        calibration/tests/data/opencv-charuco > calibration/tests/data/opencv-charuco/opencv_reference.json

The board is the one of OpenCV's ChArUco tutorials: 5×7 squares, DICT_6X6_250, square 40 mm,
marker 20 mm (the tutorials' `-w=5 -h=7 -sl=0.04 -ml=0.02 -d=10`). For each image:
cv2.aruco.CharucoDetector(board) with default parameters, detectBoard → the ChArUco corners by
id and the markers by id. For the four whole-board views img_00 … img_03 (the ones OpenCV's
samples/tutorial_camera_charuco.yml was calibrated from): cv2.calibrateCamera on
board.matchImagePoints, with the default model (fx, fy, cx, cy, k1, k2, p1, p2, k3) and with
k3 fixed at 0 (CALIB_FIX_K3), square size in mm, through calibrateCameraExtended so that
OpenCV's own standard deviations of fx, fy, cx, cy are recorded too.
"""

import glob
import json
import os
import sys

import cv2
import numpy as np

SQUARES = (5, 7)
SQUARE_MM = 40.0
MARKER_MM = 20.0
DICTIONARY = cv2.aruco.DICT_6X6_250
CALIBRATION_IMAGES = ["img_00.jpg", "img_01.jpg", "img_02.jpg", "img_03.jpg"]


def main(folder):
    dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARY)
    board = cv2.aruco.CharucoBoard(SQUARES, SQUARE_MM, MARKER_MM, dictionary)
    detector = cv2.aruco.CharucoDetector(board)
    out = {
        "opencv_version": cv2.__version__,
        "board": {
            "squares": list(SQUARES),
            "square_mm": SQUARE_MM,
            "marker_mm": MARKER_MM,
            "dictionary": "6x6_250",
        },
        "images": {},
        "cameras": {},
    }
    size = None
    detections = {}
    for path in sorted(glob.glob(os.path.join(folder, "*.jpg"))):
        gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        size = gray.shape[::-1]
        corners, corner_ids, markers, marker_ids = detector.detectBoard(gray)
        name = os.path.basename(path)
        entry = {"corners": {}, "markers": {}}
        if corner_ids is not None:
            for i, xy in zip(corner_ids.ravel(), corners.reshape(-1, 2)):
                entry["corners"][str(int(i))] = [float(xy[0]), float(xy[1])]
        if marker_ids is not None:
            for i, quad in zip(marker_ids.ravel(), markers):
                entry["markers"][str(int(i))] = [[float(x), float(y)] for x, y in quad.reshape(-1, 2)]
        out["images"][name] = entry
        detections[name] = (corners, corner_ids)
    object_points, image_points = [], []
    for name in CALIBRATION_IMAGES:
        corners, ids = detections[name]
        obj, img = board.matchImagePoints(corners, ids)
        object_points.append(obj)
        image_points.append(img)
    for label, flags in (("default", 0), ("fix_k3", cv2.CALIB_FIX_K3)):
        rms, matrix, dist, _, _, std_intrinsics, _, _ = cv2.calibrateCameraExtended(
            object_points, image_points, size, None, None, flags=flags
        )
        std = std_intrinsics.ravel()
        out["cameras"][label] = {
            "images": CALIBRATION_IMAGES,
            "width": size[0],
            "height": size[1],
            "fx": float(matrix[0, 0]),
            "fy": float(matrix[1, 1]),
            "cx": float(matrix[0, 2]),
            "cy": float(matrix[1, 2]),
            "dist": [float(d) for d in dist.ravel()[:5]],
            "rms_px": float(rms),
            # OpenCV's standard deviations of fx, fy, cx, cy from the fit's covariance.
            "std_fx": float(std[0]),
            "std_fy": float(std[1]),
            "std_cx": float(std[2]),
            "std_cy": float(std[3]),
        }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "calibration/tests/data/opencv-charuco")
