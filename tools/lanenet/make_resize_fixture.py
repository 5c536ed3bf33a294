"""Expected outputs of OpenCV's uint8 INTER_LINEAR resize for lkalert's preprocessing test.

    python make_resize_fixture.py --data ../../../shared/data --out ../../tests/fixtures/lanenet

Inputs are lossless so that both sides see the same pixels (JPEG decoders differ by a level or
so, which is not what this test is about): a TuSimple PNG (1280x720 → 512x256, downscale), an
OpenLKA frame as decoded by cv2.imread and stored as PNG (526x330, the dataset's geometry) and a
crop of it (upscale). Writes `resize_opencv.safetensors` (BGR, HWC) and `resize.json`.
"""
import argparse
import json
import os

import cv2
import numpy as np
from safetensors.numpy import save_file

TUSIMPLE_PNG = "tusimple-sample/train-example/image/0001.png"
OPENLKA_JPEG = (
    "openlka-failure-sample/CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/00000011--858b557bc6/1--5/frame_0004.jpg"
)
OPENLKA_PNG = "openlka_frame_0004.png"
CROP = {"x": 101, "y": 57, "width": 301, "height": 203}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    openlka = cv2.imread(os.path.join(args.data, OPENLKA_JPEG), cv2.IMREAD_COLOR)
    cv2.imwrite(os.path.join(args.out, OPENLKA_PNG), openlka)
    crop = openlka[CROP["y"]: CROP["y"] + CROP["height"], CROP["x"]: CROP["x"] + CROP["width"]]
    cases = [
        {"source": "data", "path": TUSIMPLE_PNG, "image": cv2.imread(os.path.join(args.data, TUSIMPLE_PNG))},
        {"source": "fixture", "path": OPENLKA_PNG, "image": openlka},
        {"source": "fixture", "path": OPENLKA_PNG, "crop": CROP, "image": crop},
    ]
    tensors = {}
    for i, case in enumerate(cases):
        tensors[f"case_{i}"] = cv2.resize(case.pop("image"), (512, 256), interpolation=cv2.INTER_LINEAR)
    save_file(tensors, os.path.join(args.out, "resize_opencv.safetensors"))
    with open(os.path.join(args.out, "resize.json"), "w") as f:
        json.dump({"generator": "tools/lanenet/make_resize_fixture.py", "opencv": cv2.__version__,
                   "channels": "BGR", "cases": cases}, f, indent=2)
    print("wrote", len(cases), "cases;", np.mean([t.mean() for t in tensors.values()]))


if __name__ == "__main__":
    main()
