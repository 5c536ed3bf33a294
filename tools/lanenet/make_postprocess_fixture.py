"""Reference outputs of the public LaneNet post-process for lkalert's post-process test.

    python make_postprocess_fixture.py --lanenet-src CHECKOUT --data ../../../shared/data \
        --out ../../tests/fixtures/lanenet

Inputs are real lane structure: masks recovered from OpenLKA figures (the 512x256 content box
resampled back, threshold 127) and, as a 4-D "embedding", the recovered instance image's
channels (e0 = B, e1 = G, e2 = R, e3 = 0: also exercises a constant feature). The public
`lanenet_postprocess` functions then run exactly as `LaneNetPostProcessor.postprocess` calls
them: close (5x5 ellipse), drop 8-connected components of <= 100 px, StandardScaler + DBSCAN
(eps, min_samples from config/tusimple_lanenet.yaml) on the embedding of the remaining pixels.
"""
import argparse
import glob
import json
import os
import sys

import numpy as np
from PIL import Image
from safetensors.numpy import save_file

BOX = (80, 118.4, 576, 366.4)
# (rank by lane-pixel count among all OpenLKA masks, from the top; min_samples values to run)
# The public min_samples 1000 finds no lane in small masks, so a lower value is also checked.
CASES = [(0, [1000]), (4, [1000, 100]), ("median", [1000])]


def recover(path, mode):
    img = Image.open(path).convert(mode)
    return np.asarray(img.transform((512, 256), Image.EXTENT, BOX, Image.BILINEAR))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lanenet-src", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    data, out = os.path.abspath(args.data), os.path.abspath(args.out)
    os.chdir(args.lanenet_src)
    sys.path.insert(0, os.path.abspath(args.lanenet_src))
    from lanenet_model import lanenet_postprocess as pp
    from local_utils.config_utils import parse_config_utils

    cfg = parse_config_utils.lanenet_cfg
    cluster = pp._LaneNetCluster(cfg)
    root = os.path.join(data, "openlka-failure-sample")
    masks = sorted(glob.glob(os.path.join(root, "**", "binary_*.jpg"), recursive=True))
    sizes = sorted(((recover(p, "L") > 127).sum(), os.path.relpath(p, root)) for p in masks)[::-1]
    tensors, summary = {}, []
    for i, (rank, min_samples_list) in enumerate(CASES):
        rel = sizes[len(sizes) // 2 if rank == "median" else rank][1]
        binary = recover(os.path.join(root, rel), "L") > 127
        rgb = recover(os.path.join(root, rel.replace("binary_", "instance_")), "RGB")
        embedding = np.zeros((256, 512, 4), np.float32)
        embedding[..., :3] = rgb[..., ::-1]

        # LaneNetPostProcessor.postprocess, up to the clustering.
        mask = np.array(binary * 255, dtype=np.uint8)
        closed = pp._morphological_process(mask, kernel_size=5)
        _, labels, stats, _ = pp._connect_components_analysis(image=closed)
        cleaned = closed.copy()
        for index, stat in enumerate(stats):
            if stat[4] <= 100:
                cleaned[np.where(labels == index)] = 0
        feats = cluster._get_lane_embedding_feats(binary_seg_ret=cleaned, instance_seg_ret=embedding)
        coords = feats["lane_coordinates"]
        # bit 0: recovered mask (input), bit 1: mask after close + small-component removal.
        tensors[f"masks_{i}"] = (binary.astype(np.uint8) | ((cleaned == 255).astype(np.uint8) << 1))
        tensors[f"embedding_{i}"] = embedding[..., :3].astype(np.uint8)
        case = {"mask": rel, "lane_pixels": int(len(coords)), "runs": []}
        for min_samples in min_samples_list:
            cfg.POSTPROCESS.DBSCAN_MIN_SAMPLES = min_samples
            db = cluster._embedding_feats_dbscan_cluster(embedding_image_feats=feats["lane_embedding_feats"])
            lane_labels = np.full((256, 512), -2, np.int8)
            lane_labels[coords[:, 1], coords[:, 0]] = db["db_labels"]
            # Stored shifted by 2 as uint8 (0 = not a lane pixel, 1 = noise, k + 2 = cluster k).
            tensors[f"labels_{i}_min_samples_{min_samples}"] = (lane_labels + 2).astype(np.uint8)
            case["runs"].append({"min_samples": min_samples, "clusters": len(set(db["db_labels"].tolist()) - {-1}),
                                 "noise": int((db["db_labels"] == -1).sum())})
        summary.append(case)
        print(case)
    save_file(tensors, os.path.join(out, "postprocess_reference.safetensors"))
    with open(os.path.join(out, "postprocess.json"), "w") as f:
        json.dump({"generator": "tools/lanenet/make_postprocess_fixture.py",
                   "dbscan_eps": cfg.POSTPROCESS.DBSCAN_EPS, "embedding": "e0..e2 stored, e3 = 0",
                   "labels": "uint8 label + 2; label -2 = not a lane pixel after cleaning, -1 = DBSCAN noise, k = cluster",
                   "cases": summary}, f, indent=2)


if __name__ == "__main__":
    main()
