"""Builds the public TensorFlow LaneNet (MaybeShewill-CV/lanenet-lane-detection) under TF 2.x.

The public code targets TF 1.15. Three small shims let its own graph-building code run unchanged
under `tensorflow.compat.v1`:
  1. `TF_USE_LEGACY_KERAS=1`, so `tf.layers.batch_normalization` exists (provided by tf_keras);
  2. `tf.contrib.layers.variance_scaling_initializer`, removed in TF 2;
  3. `get_variable` shapes cast to int (the public code passes `in_channel / split`, a float).
The public modules import `tensorflow`, so the compat module stands in for it via `sys.modules`.
"""
import os
import sys
import types

os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

# oneDNN reorders float sums; plain kernels keep the reference closer to textbook f32 maths.
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # callers may override

import tensorflow.compat.v1 as tf  # noqa: E402

tf.disable_v2_behavior()

_contrib_layers = types.SimpleNamespace(
    variance_scaling_initializer=lambda *a, **k: tf.variance_scaling_initializer(*a, **k)
)
tf.contrib = types.SimpleNamespace(layers=_contrib_layers)

_get_variable = tf.get_variable


def _get_variable_int_shape(name, shape=None, *args, **kwargs):
    if shape is not None:
        shape = [int(s) for s in shape]
    return _get_variable(name, shape, *args, **kwargs)


tf.get_variable = _get_variable_int_shape
sys.modules["tensorflow"] = tf


def import_lanenet(src_dir):
    """Imports the public `lanenet_model.lanenet` and its config from a checkout at `src_dir`."""
    src_dir = os.path.abspath(src_dir)
    # parse_config_utils reads ./config/tusimple_lanenet.yaml relative to the working directory.
    os.chdir(src_dir)
    sys.path.insert(0, src_dir)
    from lanenet_model import lanenet  # noqa: E402
    from local_utils.config_utils import parse_config_utils  # noqa: E402

    return lanenet, parse_config_utils.lanenet_cfg


def build_test_graph(src_dir, batch):
    """The graph `tools/test_lanenet.py` builds: input placeholder, argmax, embedding, logits."""
    lanenet, cfg = import_lanenet(src_dir)
    input_tensor = tf.placeholder(tf.float32, [batch, 256, 512, 3], name="input_tensor")
    net = lanenet.LaneNet(phase="test", cfg=cfg)
    binary, instance = net.inference(input_tensor=input_tensor, name="LaneNet")
    # The back end's softmax takes the binary logits; fetch them through it.
    softmax = [op for op in tf.get_default_graph().get_operations() if op.type == "Softmax"][0]
    logits = softmax.inputs[0]
    return cfg, input_tensor, binary, instance, logits
