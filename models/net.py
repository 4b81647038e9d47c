"""The detector: a fixed in-graph normalisation (ONNX only, no parameters) and a small
fully-convolutional trunk at stride 4 (trained in JAX, exported to ONNX with the same
semantics), plus the contract's post-processing.

Graph (input `maps` [N, 2, H, W], H and W multiples of 16):

* e = ch0, m = ch1, A = e m.
* fine residuals: r = 100 (e - box9(A) / (box9(m) + eps)) m (centimetres, separable 9 x 9
  box mean over the valid pixels; invariant to a constant offset of e); f1 = [clip(r, -3, 3),
  clip(r, -20, 20) / 4] (the wide copy tells a panel's 1-2.5 cm step from a reveal's
  decimetres, which look alike once clipped to 3 cm).
* A4, M4 = 4 x 4 / stride-4 average pools of A and m; e4 = A4 / (M4 + eps);
  rk = 100 (e4 - boxk(A4) / (boxk(M4) + eps)) M4 for k in (9, 31) cells;
  s4 = [clip(r9, -5, 5), clip(r31, -5, 5), clip(r9, -20, 20) / 4, M4].
* trunk: relu(conv4x4/4([f1, m])) (12 ch) ++ s4 -> 3 x 3 convs, dilations 1, 2, 4, 8, 16, 1
  (24 ch, relu) -> 1 x 1 conv (4) -> softmax over channels = `scores` [N, 4, H/4, W/4].
  The 1 x 1 conv is exported calibrated: multiplied by a temperature T and with a bias b
  added to the background logit (both chosen on training maps, see train.py).
"""

import numpy as np

STRIDE = 4
EPS = 1e-6
C1 = 12
CH = 24
DILATIONS = (1, 2, 4, 8, 16, 1)
MIN_CELLS = 4
CLASSES = ["background", "surface_void", "misalignment", "rebar_exposure"]


def param_shapes():
    shapes = {"w0": (C1, 3, 4, 4), "b0": (C1,)}
    cin = C1 + 4
    for i, _ in enumerate(DILATIONS):
        shapes[f"w{i + 1}"] = (CH, cin, 3, 3)
        shapes[f"b{i + 1}"] = (CH,)
        cin = CH
    shapes["wo"] = (4, CH, 1, 1)
    shapes["bo"] = (4,)
    return shapes


def init_params(rng):
    p = {}
    for k, s in param_shapes().items():
        if k.startswith("w"):
            fan_in = s[1] * s[2] * s[3]
            p[k] = (rng.standard_normal(s) * np.sqrt(2.0 / fan_in)).astype(np.float32)
        else:
            p[k] = np.zeros(s, np.float32)
    return p


# ----------------------------------------------------------------------------- ONNX graph


def _box(helper, nodes, x, k, name):
    """Separable k x k box mean (AveragePool, zero pads not counted)."""
    h = f"{name}_h"
    nodes.append(helper.make_node("AveragePool", [x], [h], kernel_shape=[1, k],
                                  pads=[0, k // 2, 0, k // 2], name=h))
    nodes.append(helper.make_node("AveragePool", [h], [name], kernel_shape=[k, 1],
                                  pads=[k // 2, 0, k // 2, 0], name=name))
    return name


def _residual(helper, nodes, e, a, m, w, k, lim, name):
    """clip(100 (e - box(a) / (box(m) + eps)) w, -lim, lim)."""
    sa = _box(helper, nodes, a, k, f"{name}_sa")
    sm = _box(helper, nodes, m, k, f"{name}_sm")
    nodes += [
        helper.make_node("Add", [sm, "eps"], [f"{name}_d"]),
        helper.make_node("Div", [sa, f"{name}_d"], [f"{name}_mean"]),
        helper.make_node("Sub", [e, f"{name}_mean"], [f"{name}_r"]),
        helper.make_node("Mul", [f"{name}_r", w], [f"{name}_rw"]),
        helper.make_node("Mul", [f"{name}_rw", "hundred"], [f"{name}_cm"]),
        helper.make_node("Clip", [f"{name}_cm", f"lo{lim}", f"hi{lim}"], [name]),
    ]
    return name


def preprocess_nodes(helper, TP):
    """Nodes from `maps` to the normalised features: f1 [N,1,H,W], m, s4 = [f9, f31, M4]."""
    from onnx import numpy_helper

    inits = [
        numpy_helper.from_array(np.array(EPS, np.float32), "eps"),
        numpy_helper.from_array(np.array(100.0, np.float32), "hundred"),
        numpy_helper.from_array(np.array(-3.0, np.float32), "lo3"),
        numpy_helper.from_array(np.array(3.0, np.float32), "hi3"),
        numpy_helper.from_array(np.array(-5.0, np.float32), "lo5"),
        numpy_helper.from_array(np.array(5.0, np.float32), "hi5"),
        numpy_helper.from_array(np.array(-20.0, np.float32), "lo20"),
        numpy_helper.from_array(np.array(20.0, np.float32), "hi20"),
        numpy_helper.from_array(np.array(0.25, np.float32), "quarter"),
        numpy_helper.from_array(np.array([1, 1], np.int64), "split_sizes"),
    ]
    nodes = [
        helper.make_node("Split", ["maps", "split_sizes"], ["e", "m"], axis=1),
        helper.make_node("Mul", ["e", "m"], ["A"]),
    ]
    _residual(helper, nodes, "e", "A", "m", "m", 9, 3, "f1n")
    # The same residual over a wider range (+-20 cm, scaled by 1/4): a panel's 1-2.5 cm step
    # and a reveal's or a wall end's step of many centimetres look alike once clipped to 3 cm.
    _residual(helper, nodes, "e", "A", "m", "m", 9, 20, "f1w_")
    nodes += [
        helper.make_node("Mul", ["f1w_", "quarter"], ["f1w"]),
        helper.make_node("Concat", ["f1n", "f1w"], ["f1"], axis=1),
    ]
    nodes += [
        helper.make_node("AveragePool", ["A"], ["A4"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("AveragePool", ["m"], ["M4"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Add", ["M4", "eps"], ["M4e"]),
        helper.make_node("Div", ["A4", "M4e"], ["e4"]),
    ]
    _residual(helper, nodes, "e4", "A4", "M4", "M4", 9, 5, "f9")
    _residual(helper, nodes, "e4", "A4", "M4", "M4", 31, 5, "f31")
    _residual(helper, nodes, "e4", "A4", "M4", "M4", 9, 20, "f9w_")
    nodes.append(helper.make_node("Mul", ["f9w_", "quarter"], ["f9w"]))
    nodes.append(helper.make_node("Concat", ["f9", "f31", "f9w", "M4"], ["s4"], axis=1))
    return nodes, inits


def build_onnx(params=None, preprocess_only=False, temperature=1.0, bg_bias=0.0):
    import onnx
    from onnx import TensorProto as TP, helper, numpy_helper

    nodes, inits = preprocess_nodes(helper, TP)
    inp = helper.make_tensor_value_info("maps", TP.FLOAT, ["N", 2, "H", "W"])
    if preprocess_only:
        outs = [
            helper.make_tensor_value_info("f1", TP.FLOAT, ["N", 2, "H", "W"]),
            helper.make_tensor_value_info("s4", TP.FLOAT, ["N", 4, "H4", "W4"]),
        ]
    else:
        for k in sorted(params):
            v = np.asarray(params[k], np.float32)
            if k in ("wo", "bo"):
                v = (v * np.float32(temperature)).astype(np.float32)
            if k == "bo":
                v = v.copy()
                v[0] += np.float32(bg_bias)
            inits.append(numpy_helper.from_array(v, k))
        nodes += [
            helper.make_node("Concat", ["f1", "m"], ["x0"], axis=1),
            helper.make_node("Conv", ["x0", "w0", "b0"], ["c0"], kernel_shape=[4, 4],
                             strides=[4, 4]),
            helper.make_node("Relu", ["c0"], ["r0"]),
            helper.make_node("Concat", ["r0", "s4"], ["h0"], axis=1),
        ]
        x = "h0"
        for i, d in enumerate(DILATIONS):
            nodes += [
                helper.make_node("Conv", [x, f"w{i + 1}", f"b{i + 1}"], [f"c{i + 1}"],
                                 kernel_shape=[3, 3], dilations=[d, d], pads=[d, d, d, d]),
                helper.make_node("Relu", [f"c{i + 1}"], [f"h{i + 1}"]),
            ]
            x = f"h{i + 1}"
        nodes += [
            helper.make_node("Conv", [x, "wo", "bo"], ["logits"], kernel_shape=[1, 1]),
            helper.make_node("Softmax", ["logits"], ["scores"], axis=1),
        ]
        outs = [helper.make_tensor_value_info("scores", TP.FLOAT, ["N", 4, "H4", "W4"])]
    g = helper.make_graph(nodes, "eds_detect", [inp], outs, initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)],
                          producer_name="edgesentry-models-train", producer_version="1")
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def session(model_bytes, threads=1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])


# ----------------------------------------------------------------------------- JAX trunk


def jax_forward(params, f1, m, s4):
    """Logits [N, 4, H/4, W/4] from the preprocessed features (same semantics as the graph)."""
    import jax
    import jax.numpy as jnp

    dn = ("NCHW", "OIHW", "NCHW")

    def conv(x, w, b, stride=1, dil=1, pad=0):
        y = jax.lax.conv_general_dilated(x, w, (stride, stride), [(pad, pad), (pad, pad)],
                                         rhs_dilation=(dil, dil), dimension_numbers=dn)
        return y + b[None, :, None, None]

    x0 = jnp.concatenate([f1, m], axis=1)
    h = jax.nn.relu(conv(x0, params["w0"], params["b0"], stride=4))
    h = jnp.concatenate([h, s4], axis=1)
    for i, d in enumerate(DILATIONS):
        h = jax.nn.relu(conv(h, params[f"w{i + 1}"], params[f"b{i + 1}"], dil=d, pad=d))
    return conv(h, params["wo"], params["bo"])


# ----------------------------------------------------------------------------- post-processing


def components(mask):
    """8-connected components of a boolean grid: list of (rows, cols) index arrays."""
    h, w = mask.shape
    seen = np.zeros_like(mask, bool)
    out = []
    for r0, c0 in zip(*np.nonzero(mask)):
        if seen[r0, c0]:
            continue
        stack = [(r0, c0)]
        seen[r0, c0] = True
        rr, cc = [], []
        while stack:
            r, c = stack.pop()
            rr.append(r)
            cc.append(c)
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    y, x = r + dr, c + dc
                    if 0 <= y < h and 0 <= x < w and mask[y, x] and not seen[y, x]:
                        seen[y, x] = True
                        stack.append((y, x))
        out.append((np.array(rr), np.array(cc)))
    return out


def detections(scores, width, height, threshold=0.5, min_cells=MIN_CELLS):
    """The contract's post-processing of one map's scores [4, Hs, Ws]: list of
    (class, confidence, [x, y, w, h]) with the box clipped to width x height pixels."""
    stride = STRIDE
    arg = np.argmax(scores, axis=0)
    out = []
    for c in range(1, scores.shape[0]):
        mask = (arg == c) & (scores[c] >= threshold)
        for rr, cc in components(mask):
            if len(rr) < min_cells:
                continue
            x0, y0 = cc.min() * stride, rr.min() * stride
            x1 = (cc.max() + 1) * stride
            y1 = (rr.max() + 1) * stride
            x1, y1 = min(x1, width), min(y1, height)
            if x1 <= x0 or y1 <= y0:
                continue
            out.append((c, float(scores[c][rr, cc].mean()), [int(x0), int(y0), int(x1 - x0),
                                                            int(y1 - y0)]))
    return out


def iou(a, b):
    ax1, ay1, bx1, by1 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax1, bx1) - max(a[0], b[0]))
    ih = max(0.0, min(ay1, by1) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0
