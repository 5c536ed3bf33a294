"""TF reference throughput for lkalert's LaneNet benchmark: the public test graph on CPU.

    python bench_tf.py --lanenet-src CHECKOUT [--iters 5]

Builds the public graph (random weights: speed does not depend on values) and times
`sess.run` on 512x256 input at batch 1 and 8, after a warm-up, as `examples/lanenet_bench.rs`
does for lkalert. oneDNN stays at TF's default (on) unless TF_ENABLE_ONEDNN_OPTS is set.
"""
import argparse
import os
import time

os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "1")

import numpy as np  # noqa: E402

import tf_lanenet  # noqa: E402
from tf_lanenet import tf  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lanenet-src", required=True)
    ap.add_argument("--iters", type=int, default=5)
    args = ap.parse_args()
    print("tensorflow", tf.__version__, "oneDNN", os.environ["TF_ENABLE_ONEDNN_OPTS"])
    for batch in [1, 8]:
        g = tf.Graph()
        with g.as_default():
            _, input_tensor, binary, instance, _ = tf_lanenet.build_test_graph(args.lanenet_src, batch)
            with tf.Session() as sess:
                sess.run(tf.global_variables_initializer())
                feed = {input_tensor: np.random.default_rng(0).uniform(-1, 1, (batch, 256, 512, 3)).astype(np.float32)}
                sess.run([binary, instance], feed_dict=feed)
                start = time.perf_counter()
                for _ in range(args.iters):
                    sess.run([binary, instance], feed_dict=feed)
                per_frame = (time.perf_counter() - start) / (args.iters * batch)
                print(f"batch {batch}: {1 / per_frame:.1f} frames/s ({per_frame * 1e3:.1f} ms/frame)")


if __name__ == "__main__":
    main()
