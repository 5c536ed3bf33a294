"""Renders the static parts of the OpenLKA guidance figures (axes, ticks, labels) for lkalert.

    python render_chrome.py --out ../../src/guidance/assets

The dataset's `binary_*.jpg` / `instance_*.jpg` are the public LaneNet test script's figures:
`plt.figure(); plt.imshow(image_512x256)` saved at matplotlib's defaults (6.4x4.8 in, 100 dpi).
This draws the same figure twice, with an all-black and an all-white 512x256 image. Where the
two agree the pixel is chrome; elsewhere their difference is the weight of the content, so lkalert
composites `black + (white - black) / 255 * content` with its own resampled content.
"""
import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def render(value, path):
    fig = plt.figure()
    plt.imshow(np.full((256, 512, 3), value, np.uint8))
    fig.savefig(path)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for name, value in [("black", 0), ("white", 255)]:
        path = os.path.join(args.out, f"openlka_chrome_{name}.png")
        render(value, path)
        print("wrote", path, matplotlib.__version__)


if __name__ == "__main__":
    main()
