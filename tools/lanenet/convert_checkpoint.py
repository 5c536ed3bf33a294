"""Converts a LaneNet (BiSeNetV2) TensorFlow checkpoint to one safetensors file for lkalert.

    python convert_checkpoint.py tusimple_lanenet.ckpt lanenet.safetensors [--dtype f16]

Each tensor keeps its TF variable name (e.g. `LaneNet/bisenetv2_frontend/detail_branch/stage_1/
conv_block_1_repeat_1/3x3_conv/conv/W`). Trainable variables take the value of their
ExponentialMovingAverage shadow when the checkpoint has one (`moving_avg/<name>/
ExponentialMovingAverage`), exactly as the public test script restores them; BN moving
statistics are stored under their own names. Layouts change to candle's:
  conv `W`             HWIO [kh, kw, Ci, Co]  -> OIHW [Co, Ci, kh, kw]
  `depthwise_filter_w` [kh, kw, C, m]         -> [C*m, 1, kh, kw] (grouped conv, groups = C)
BN tensors (`gamma`, `beta`, `moving_mean`, `moving_variance`) stay 1-D.
"""
import argparse

import numpy as np
from safetensors.numpy import save_file

MODEL_SUFFIXES = ("/W", "/depthwise_filter_w", "/gamma", "/beta", "/moving_mean", "/moving_variance")
EMA_SUFFIX = "/ExponentialMovingAverage"


def to_candle_layout(name, value):
    if name.endswith("/W"):
        return np.ascontiguousarray(value.transpose(3, 2, 0, 1))
    if name.endswith("/depthwise_filter_w"):
        kh, kw, c, m = value.shape
        return np.ascontiguousarray(value.transpose(2, 3, 0, 1).reshape(c * m, 1, kh, kw))
    return value


def model_tensors(reader):
    """Maps every LaneNet model variable name to the value the test graph restores for it."""
    names = reader.get_variable_to_shape_map().keys()
    shadows = {}
    for key in names:
        if key.endswith(EMA_SUFFIX):
            base = key[: -len(EMA_SUFFIX)]
            base = base[len("moving_avg/"):] if base.startswith("moving_avg/") else base
            shadows[base] = key
    tensors = {}
    for key in sorted(names):
        if not key.startswith("LaneNet/") or not key.endswith(MODEL_SUFFIXES):
            continue
        source = shadows.get(key, key)
        tensors[key] = reader.get_tensor(source)
    return tensors


def convert(ckpt, dtype):
    import tensorflow.compat.v1 as tf

    reader = tf.train.load_checkpoint(ckpt)
    out = {}
    for name, value in model_tensors(reader).items():
        out[name] = to_candle_layout(name, np.asarray(value, np.float32)).astype(dtype)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="checkpoint prefix, e.g. tusimple_lanenet.ckpt")
    ap.add_argument("output", help="safetensors file to write")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32")
    args = ap.parse_args()
    tensors = convert(args.checkpoint, np.float16 if args.dtype == "f16" else np.float32)
    if len(tensors) != 292:
        print(f"warning: {len(tensors)} model tensors (the BiSeNetV2 LaneNet has 292)")
    save_file(tensors, args.output)
    print(f"wrote {len(tensors)} tensors to {args.output}")


if __name__ == "__main__":
    main()
