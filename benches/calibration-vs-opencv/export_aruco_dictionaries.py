#!/usr/bin/env python3
"""Exports the bit patterns of OpenCV's predefined ArUco dictionaries that ChArUco boards use
most (4X4_50, 5X5_100, 6X6_250) as data for calibration/src/aruco.rs. They are a standard's
data (the same markers every ChArUco board printed from OpenCV carries), so they are taken
from OpenCV rather than re-derived. Test-only tooling; OpenCV is not a product dependency.

    pip install opencv-python-headless==5.1.0
    python3 benches/calibration-vs-opencv/export_aruco_dictionaries.py \
        > calibration/data/aruco_dictionaries.txt

Each marker is read from cv2.aruco.generateImageMarker at one pixel per cell (so the bits are
what OpenCV draws, in its orientation): inner cells row by row from the top-left, white = 1,
written as hexadecimal.
"""

import cv2

DICTIONARIES = ["DICT_4X4_50", "DICT_5X5_100", "DICT_6X6_250"]


def main():
    print(f"# ArUco dictionaries exported from OpenCV {cv2.__version__} by")
    print("# benches/calibration-vs-opencv/export_aruco_dictionaries.py.")
    print("# 'dictionary NAME MARKER_SIZE MAX_CORRECTION_BITS COUNT', then one marker a line:")
    print("# its MARKER_SIZE² inner cells row by row from the top-left, white = 1, as hex.")
    for name in DICTIONARIES:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        size = dictionary.markerSize
        count = dictionary.bytesList.shape[0]
        print(f"dictionary {name[5:]} {size} {dictionary.maxCorrectionBits} {count}")
        for marker in range(count):
            image = cv2.aruco.generateImageMarker(dictionary, marker, size + 2, borderBits=1)
            value = 0
            for row in range(size):
                for column in range(size):
                    value = (value << 1) | int(image[row + 1, column + 1] > 127)
            print(f"{value:x}")


if __name__ == "__main__":
    main()
