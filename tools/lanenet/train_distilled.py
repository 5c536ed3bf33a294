#!/usr/bin/env python3
"""Trains the public LaneNet (BiSeNetV2, its own TF graph and losses) on the public LaneNet's
masks from the OpenLKA sample, plus the TuSimple examples: the weights of the default pack.

Data: the folder `lkalert lanenet teacher` writes (512x256 frames as the service resizes them,
the teacher's binary mask, instance labels from its clustered embedding colours; held-out clips
in `heldout/`, never read here). The graph and the losses are the public code's
(`LaneNet.compute_loss`: class-weighted binary cross-entropy, discriminative loss on the
embedding, L2 regularisation), built by tools/lanenet/tf_lanenet.py from a checkout of
MaybeShewill-CV/lanenet-lane-detection. What differs from its trainer, and why: Adam instead of
SGD with momentum (a few thousand steps on a CPU instead of 905 epochs on GPUs), no moving
average of the weights (its 0.9995 decay needs far more steps than this run makes), and the
augmentation is a horizontal flip and colour jitter (no random crop: the service never crops).

    python tools/lanenet/train_distilled.py --data TEACHER_DIR --lanenet-src LANENET_CHECKOUT \
        --out OUT_DIR [--steps 3000] [--batch 4] [--resume EARLIER_OUT_DIR/lanenet.ckpt]

`--resume` starts from an earlier run's checkpoint (weights and Adam's moments) and runs
`--steps` more with a fresh poly schedule from `--lr`; training.json then carries the earlier
run's curve, its steps counted on.

Writes OUT_DIR/lanenet.ckpt* and OUT_DIR/lanenet.safetensors (f16, the converter's layout) and
OUT_DIR/training.json (the settings, the loss curve, the time).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def load_examples(data: Path):
    """(BGR float input in [-1, 1], binary label, instance label) for every training example."""
    rows = [json.loads(line) for line in (data / "manifest.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["split"] == "train"]
    images, binaries, instances = [], [], []
    for r in rows:
        stem = data / r["stem"]
        rgb = np.asarray(Image.open(f"{stem}_input.png").convert("RGB"), np.float32)
        images.append(rgb[:, :, ::-1] / 127.5 - 1.0)  # BGR, as the public test and train scripts feed it
        binaries.append((np.asarray(Image.open(f"{stem}_binary.png")) > 127).astype(np.float32)[:, :, None])
        instances.append(np.asarray(Image.open(f"{stem}_instance.png"), np.float32))
    return np.stack(images), np.stack(binaries), np.stack(instances), rows


def augment(rng: random.Random, image, binary, instance):
    if rng.random() < 0.5:
        image, binary, instance = image[:, ::-1], binary[:, ::-1], instance[:, ::-1]
    # Brightness and contrast jitter in the normalised space, clipped to its range.
    contrast = rng.uniform(0.7, 1.3)
    brightness = rng.uniform(-0.2, 0.2)
    image = np.clip(image * contrast + brightness, -1.0, 1.0)
    return image, binary, instance


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--lanenet-src", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="TF intra-op threads (0: all cores)")
    ap.add_argument("--save-every", type=int, default=250, help="write checkpoint and weights every N steps")
    ap.add_argument("--resume", type=Path, help="an earlier run's lanenet.ckpt to go on from")
    args = ap.parse_args()
    data, out = args.data.resolve(), args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)

    images, binaries, instances, rows = load_examples(data)
    print(f"{len(rows)} training examples", flush=True)

    # oneDNN's kernels train 1.7x faster here (2.3 against 3.9 s a step, batch 4, on an AVX2 CPU);
    # tf_lanenet turns them off by default for the bit-stable parity fixtures, which training
    # does not need.
    os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "1")
    import tf_lanenet  # noqa: E402  (sets the TF environment before TF loads)
    from tf_lanenet import tf  # noqa: E402
    import convert_checkpoint  # noqa: E402

    lanenet, cfg = tf_lanenet.import_lanenet(str(args.lanenet_src))
    tf.set_random_seed(args.seed)
    rng = random.Random(args.seed)
    b = args.batch
    x = tf.placeholder(tf.float32, [b, 256, 512, 3], name="input_tensor")
    y_bin = tf.placeholder(tf.float32, [b, 256, 512, 1], name="binary_label")
    y_inst = tf.placeholder(tf.float32, [b, 256, 512], name="instance_label")
    lr = tf.placeholder(tf.float32, [], name="lr")
    net = lanenet.LaneNet(phase="train", cfg=cfg)
    losses = net.compute_loss(input_tensor=x, binary_label=y_bin, instance_label=y_inst, name="LaneNet", reuse=False)
    step_op = tf.train.AdamOptimizer(learning_rate=lr).minimize(losses["total_loss"])
    with tf.control_dependencies([step_op] + tf.get_collection(tf.GraphKeys.UPDATE_OPS)):
        train_op = tf.no_op()
    saver = tf.train.Saver(tf.global_variables())
    config = tf.ConfigProto(intra_op_parallelism_threads=args.threads, inter_op_parallelism_threads=1)
    curve, done_before, seconds_before = [], 0, 0.0
    if args.resume:
        earlier = json.loads((args.resume.parent / "training.json").read_text())
        curve, done_before, seconds_before = earlier["curve"], earlier["steps"], earlier["seconds"]
    started = time.time()
    from safetensors.numpy import save_file  # noqa: E402

    def save(sess, step: int) -> None:
        """The checkpoint (to resume from), the service's f16 weights and training.json, as of now."""
        ckpt = saver.save(sess, str(out / "lanenet.ckpt"))
        tensors = convert_checkpoint.convert(ckpt, np.float16)
        save_file(tensors, str(out / "lanenet.safetensors"))
        seconds = seconds_before + time.time() - started
        (out / "training.json").write_text(json.dumps({
            "examples": len(rows), "steps": done_before + step, "batch": b, "lr": args.lr,
            "seed": args.seed, "resumed_after": done_before or None, "optimizer": "adam",
            "schedule": "poly 0.9", "onednn": os.environ.get("TF_ENABLE_ONEDNN_OPTS"),
            "seconds": round(seconds, 1), "tensors": len(tensors), "curve": curve,
        }, indent=2) + "\n")
        print(f"wrote {out / 'lanenet.safetensors'} ({len(tensors)} tensors) at step "
              f"{done_before + step}, after {seconds:.0f} s", flush=True)

    with tf.Session(config=config) as sess:
        sess.run(tf.global_variables_initializer())
        if args.resume:
            saver.restore(sess, str(args.resume))
            print(f"resumed from {args.resume} after {done_before} steps", flush=True)
        order: list[int] = []
        for step in range(1, args.steps + 1):
            batch = []
            for _ in range(b):
                if not order:
                    order = list(range(len(rows)))
                    rng.shuffle(order)
                i = order.pop()
                batch.append(augment(rng, images[i], binaries[i], instances[i]))
            # Poly decay as the public trainer, from --lr to near zero over the run.
            rate = args.lr * (1.0 - (step - 1) / args.steps) ** 0.9
            feed = {x: np.stack([e[0] for e in batch]), y_bin: np.stack([e[1] for e in batch]),
                    y_inst: np.stack([e[2] for e in batch]), lr: rate}
            _, total, bce, disc = sess.run(
                [train_op, losses["total_loss"], losses["binary_seg_loss"], losses["discriminative_loss"]], feed)
            if step % 25 == 0 or step == 1:
                elapsed = seconds_before + time.time() - started
                curve.append({"step": done_before + step, "total": float(total), "binary": float(bce),
                              "discriminative": float(disc), "seconds": round(elapsed, 1)})
                print(json.dumps(curve[-1]), flush=True)
            if step == args.steps or (args.save_every and step % args.save_every == 0):
                save(sess, step)


if __name__ == "__main__":
    main()
