"""The simulator's fast integer kernels equal a straightforward int64 computation, bit for bit,
on random layers and on the largest int16 values (where a float64 sum stops being exact first)."""

from __future__ import annotations

import numpy as np
import pytest

from edgec.backends.x5.intsim import integer_weights
from edgec.backends.x5.kernels import PreparedConv, conv2d_int, matmul_int
from edgec.quant import quantize_weight

LO, HI = -32768, 32767  # int16 activations; weights are symmetric, [-32767, 32767]


def reference_conv(x, w, strides, pads, dilations, group):
    """Direct convolution in int64: one einsum per group and kernel tap."""
    x, w = x.astype(np.int64), w.astype(np.int64)
    n, _, h, wd = x.shape
    m, cg, kh, kw = w.shape
    (pt, pl, pb, pr), (sh, sw), (dh, dw) = pads, strides, dilations
    x = np.pad(x, ((0, 0), (0, 0), (pt, pb), (pl, pr)))
    oh = (h + pt + pb - dh * (kh - 1) - 1) // sh + 1
    ow = (wd + pl + pr - dw * (kw - 1) - 1) // sw + 1
    out = np.zeros((n, m, oh, ow), np.int64)
    mg = m // group
    for g in range(group):
        for i in range(kh):
            for j in range(kw):
                win = x[:, g * cg : (g + 1) * cg, i * dh : i * dh + sh * (oh - 1) + 1 : sh, j * dw :: sw][..., :ow]
                out[:, g * mg : (g + 1) * mg] += np.einsum("mc,nchw->nmhw", w[g * mg : (g + 1) * mg, :, i, j], win)
    return out


def operands(rng, x_shape, w_shape, extreme):
    if extreme:  # all at the int16 limits, signs chosen to make sums large and mixed
        return rng.choice([float(LO), float(HI)], x_shape), rng.choice([-32767.0, 32767.0], w_shape)
    return rng.integers(LO, HI + 1, x_shape).astype(float), rng.integers(-32767, 32768, w_shape).astype(float)


CONVS = {  # name: (x shape, w shape, strides, pads, dilations, group, kernel)
    "3x3 padded (Winograd)": ((2, 32, 9, 11), (24, 32, 3, 3), (1, 1), (1, 0, 1, 2), (1, 1), 1, "winograd"),
    "3x3 many channels (Winograd)": ((1, 256, 12, 12), (8, 256, 3, 3), (1, 1), (1, 1, 1, 1), (1, 1), 1, "winograd"),
    "depthwise": ((1, 16, 8, 8), (16, 1, 3, 3), (1, 1), (1, 1, 1, 1), (1, 1), 16, "depthwise"),
    "depthwise strided": ((1, 8, 9, 9), (8, 1, 5, 5), (2, 2), (2, 2, 2, 2), (1, 1), 8, "depthwise"),
    "grouped strided": ((1, 16, 8, 8), (32, 4, 3, 3), (2, 1), (1, 1, 0, 0), (1, 1), 4, "grouped"),
    "depthwise multiplier 2": ((1, 8, 7, 7), (16, 1, 3, 3), (1, 1), (1, 1, 1, 1), (1, 1), 8, "grouped"),
    "dilated strided": ((1, 8, 12, 12), (6, 8, 5, 3), (2, 2), (2, 1, 2, 1), (2, 1), 1, "general"),
    "7x7 stride 2 (stem)": ((1, 3, 15, 15), (8, 3, 7, 7), (2, 2), (3, 3, 3, 3), (1, 1), 1, "general"),
    "1x1": ((1, 16, 6, 6), (8, 16, 1, 1), (1, 1), (0, 0, 0, 0), (1, 1), 1, "general"),
    "1x1 stride 2": ((2, 16, 6, 6), (8, 16, 1, 1), (2, 2), (0, 0, 0, 0), (1, 1), 1, "general"),
    "3x3 few channels": ((1, 3, 10, 10), (4, 3, 3, 3), (1, 1), (1, 1, 1, 1), (1, 1), 1, "general"),
    "3x3 on a small map (Winograd's weights, im2col)": (
        (1, 32, 5, 5),
        (8, 32, 3, 3),
        (1, 1),
        (1, 1, 1, 1),
        (1, 1),
        1,
        "winograd",
    ),
}


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "int16 limits"])
@pytest.mark.parametrize("name", list(CONVS))
def test_conv_kernels_equal_int64(name, extreme):
    x_shape, w_shape, strides, pads, dilations, group, kind = CONVS[name]
    rng = np.random.default_rng(len(name) + extreme)
    x, w = operands(rng, x_shape, w_shape, extreme)
    conv = PreparedConv(w, strides=strides, pads=pads, dilations=dilations, group=group)
    assert conv.kind == kind
    got = conv(x)
    expected = reference_conv(x, w, strides, pads, dilations, group)
    assert got.dtype == np.float64 and got.shape == expected.shape
    assert np.array_equal(got.astype(np.int64), expected)
    assert np.array_equal(got, np.rint(got))  # integers, nothing fractional left by the /4 of Winograd
    one_off = conv2d_int(x, w, strides=strides, pads=pads, dilations=dilations, group=group)
    assert np.array_equal(one_off, got)


def test_winograd_is_refused_where_float64_could_round():
    """The bound is checked on the prepared weights: past 2^53 the exact im2col kernel is used."""
    checker = np.array([[1, -1, 1], [-1, 1, -1], [1, -1, 1]]) * 32767.0  # transformed entries up to 9 x 32767
    w = np.broadcast_to(checker, (2, 26000, 3, 3))  # 26000 x 36 x 9 x 2^30 > 2^53
    assert PreparedConv(w, pads=(1, 1, 1, 1)).kind == "general"
    assert PreparedConv(w[:, :16], pads=(1, 1, 1, 1)).kind == "winograd"


MATMULS = {  # name: (a shape, b shape)
    "Gemm": ((7, 300), (300, 9)),
    "MatMul with rows of a 3D input": ((2, 5, 64), (64, 12)),
    "attention scores (batched)": ((2, 4, 6, 16), (2, 4, 16, 6)),
    "attention values (broadcast)": ((3, 6, 6), (1, 6, 8)),
}


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "int16 limits"])
@pytest.mark.parametrize("name", list(MATMULS))
def test_matmul_equals_int64(name, extreme):
    a_shape, b_shape = MATMULS[name]
    rng = np.random.default_rng(len(name))
    a, b = operands(rng, a_shape, b_shape, extreme)
    got = matmul_int(a, b)
    assert np.array_equal(got.astype(np.int64), np.matmul(a.astype(np.int64), b.astype(np.int64)))


def test_integer_weights_equal_quantize_weight():
    rng = np.random.default_rng(3)
    w = rng.standard_normal((16, 8, 3, 3)).astype(np.float32)
    scales = np.abs(rng.standard_normal(16)) * 1e-4 + 1e-5
    for axis, s in ((0, scales), (None, scales[:1])):
        for dtype in ("int16", "int8"):
            expected = quantize_weight(w, s, axis, dtype).astype(np.float64)
            assert np.array_equal(integer_weights(w, s, axis, dtype), expected)
