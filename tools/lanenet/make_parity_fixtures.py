"""Parity fixtures for lkalert's LaneNet: the public TF graph on real frames, random weights.

    python make_parity_fixtures.py --lanenet-src CHECKOUT --data ../../../shared/data \
        --out ../../tests/fixtures/lanenet

CHECKOUT is a checkout of MaybeShewill-CV/lanenet-lane-detection (its code is run, not copied).
Steps, mirroring the public `tools/test_lanenet.py`:
  1. build the training-side graph, create the ExponentialMovingAverage shadows inside
     `variable_scope('moving_avg')`, give every variable a random value (BN statistics included)
     (BN statistics calibrated near the real activation statistics, then perturbed) and save
     a checkpoint. Shadows and raw values differ, so a converter that ignores the EMA
     fails the parity test. Every value is f16-representable, so the f16 fixture is exact;
  2. build the test graph afresh and restore it the way test_lanenet.py does
     (`variables_to_restore()` of an EMA in scope `moving_avg`);
  3. feed frames read with cv2.imread and resized with cv2.resize(INTER_LINEAR) to 512x256,
     scaled by x/127.5 - 1, and record the binary logits, argmax and embedding;
  4. convert the checkpoint with convert_checkpoint.py (f16) into weights_f16.safetensors.
"""
import argparse
import json
import os
import tempfile

import numpy as np

import tf_lanenet
from tf_lanenet import tf

HERE = os.path.dirname(os.path.abspath(__file__))

# Frames fed to the network (paths relative to the shared data folder).
PARITY_FRAMES = [
    "tusimple-sample/test-images/0.jpg",
    "openlka-failure-sample/CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/00000011--858b557bc6/1--5/frame_0002.jpg",
]
# Rows of the full-resolution outputs kept in the fixture: stride 3 covers every row phase of
# the x8 upsampling while keeping the fixture small.
ROW_STRIDE = 3


def f16_exact(a):
    return a.astype(np.float16).astype(np.float32)


def random_value(var, rng):
    shape = var.shape.as_list()
    name = var.op.name
    if name.endswith("/gamma"):
        v = rng.uniform(0.6, 1.4, shape)
    elif name.endswith("/beta"):
        v = rng.normal(0.0, 0.1, shape)
    elif name.endswith("/moving_mean"):
        v = rng.normal(0.0, 0.2, shape)
    elif name.endswith("/moving_variance"):
        v = rng.uniform(0.5, 2.0, shape)
    else:  # conv / depthwise weights: He-normal over the fan-in keeps activations O(1).
        fan_in = shape[0] * shape[1] * (shape[2] if name.endswith("/W") else 1)
        v = rng.normal(0.0, np.sqrt(2.0 / fan_in), shape)
    return f16_exact(np.asarray(v, np.float32))


def bn_inputs(graph):
    """Maps each BN scope (`.../bn`) to the tensor its inference-time batch norm normalises."""
    out = {}
    for op in graph.get_operations():
        if op.type.startswith("FusedBatchNorm"):
            out[op.name.rsplit("/", 1)[0]] = op.inputs[0]
    return out


def calibrate_bn(sess, model_vars, graph, input_tensor, feed, rng, passes):
    """Sets BN moving statistics near the real activation statistics on the fixture frames.

    Random statistics alone make a badly conditioned network (activations drift by orders of
    magnitude), which tells nothing about a trained one. Each pass fixes at least one more layer
    in depth order; the statistics are then perturbed (mean shifted by 0.2 std, variance scaled
    by 0.7-1.3) so they stay non-trivial.
    """
    inputs = bn_inputs(graph)
    stats = {v.op.name: v for v in model_vars if v.op.name.endswith(("/moving_mean", "/moving_variance"))}
    scopes = sorted(s for s in inputs if s + "/moving_mean" in stats)
    noise = {s: (rng.normal(0.0, 0.2), rng.uniform(0.7, 1.3)) for s in scopes}
    for _ in range(passes):
        values = sess.run([inputs[s] for s in scopes], feed_dict={input_tensor: feed})
        for s, x in zip(scopes, values):
            mean = x.mean(axis=(0, 1, 2))
            var = x.var(axis=(0, 1, 2)) + 1e-2
            shift, scale = noise[s]
            stats[s + "/moving_mean"].load(f16_exact(mean + shift * np.sqrt(var)), sess)
            stats[s + "/moving_variance"].load(f16_exact(var * scale), sess)


def make_checkpoint(src, feed, ckpt, seed, passes):
    rng = np.random.default_rng(seed)
    g = tf.Graph()
    with g.as_default():
        _, input_tensor, _, _, _ = tf_lanenet.build_test_graph(src, len(feed))
        trainable = tf.trainable_variables()
        with tf.variable_scope("moving_avg"):
            ema = tf.train.ExponentialMovingAverage(0.9995)
            ema.apply(trainable)
        with tf.Session() as sess:
            sess.run(tf.global_variables_initializer())
            model_vars = [v for v in tf.global_variables() if v.op.name.startswith("LaneNet/")]
            # The values the test graph will use: trainables through their EMA shadows.
            effective = {v.op.name: random_value(v, rng) for v in trainable}
            for v in model_vars:
                v.load(effective.get(v.op.name, random_value(v, rng)), sess)
            calibrate_bn(sess, model_vars, g, input_tensor, feed, rng, passes)
            for v in trainable:
                ema.average(v).load(effective[v.op.name], sess)
                # Raw values differ from the shadows: a converter ignoring the EMA fails parity.
                v.load(random_value(v, rng), sess)
            tf.train.Saver().save(sess, ckpt)
            print(f"{len(model_vars)} model variables, {len(trainable)} EMA shadows saved")


def normalise(images):
    # As test_lanenet.py: float64 arithmetic, fed to the float32 placeholder.
    return np.stack([im / 127.5 - 1.0 for im in images]).astype(np.float32)


def run_test_graph(src, ckpt, images):
    g = tf.Graph()
    with g.as_default():
        _, input_tensor, binary, instance, logits = tf_lanenet.build_test_graph(src, len(images))
        with tf.variable_scope("moving_avg"):
            ema = tf.train.ExponentialMovingAverage(0.9995)
            restore = ema.variables_to_restore()
        saver = tf.train.Saver(restore)
        with tf.Session() as sess:
            saver.restore(sess, ckpt)
            return sess.run([binary, instance, logits], feed_dict={input_tensor: normalise(images)})


def main():
    import cv2
    from safetensors.numpy import save_file

    import convert_checkpoint

    ap = argparse.ArgumentParser()
    ap.add_argument("--lanenet-src", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--calibration-passes", type=int, default=45)
    args = ap.parse_args()
    data, out = os.path.abspath(args.data), os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)

    def load_resized(rel):
        frame = cv2.imread(os.path.join(data, rel), cv2.IMREAD_COLOR)
        if frame is None:
            raise SystemExit(f"cannot read {rel}")
        return cv2.resize(frame, (512, 256), interpolation=cv2.INTER_LINEAR)

    images = [load_resized(rel) for rel in PARITY_FRAMES]

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = os.path.join(tmp, "random_lanenet.ckpt")
        make_checkpoint(args.lanenet_src, normalise(images), ckpt, args.seed, args.calibration_passes)
        binary, embedding, logits = run_test_graph(args.lanenet_src, ckpt, images)
        weights = convert_checkpoint.convert(ckpt, np.float16)
    save_file(weights, os.path.join(out, "weights_f16.safetensors"))

    rows = np.arange(0, 256, ROW_STRIDE)
    diff = logits[..., 1] - logits[..., 0]
    print("logits |max|", np.abs(logits).max(), "embedding |max|", np.abs(embedding).max(),
          "lane fraction", binary.mean(), "min |l1-l0|", np.abs(diff).min())
    save_file(
        {
            "input_bgr": np.stack(images),
            "argmax": binary.astype(np.uint8),
            "rows": rows.astype(np.int64),
            "binary_logits_rows": np.ascontiguousarray(logits[:, rows]).astype(np.float32),
            "embedding_rows": np.ascontiguousarray(embedding[:, rows]).astype(np.float32),
        },
        os.path.join(out, "parity_tf.safetensors"),
    )
    with open(os.path.join(out, "parity.json"), "w") as f:
        json.dump(
            {
                "generator": "tools/lanenet/make_parity_fixtures.py",
                "tensorflow": tf.__version__,
                "opencv": cv2.__version__,
                "seed": args.seed,
                "parity_frames": PARITY_FRAMES,
                "row_stride": ROW_STRIDE,
                "layout": "NHWC as TF computes it; weights in candle layout (see convert_checkpoint.py)",
            },
            f,
            indent=2,
        )
    print("fixtures written to", out)


if __name__ == "__main__":
    main()
