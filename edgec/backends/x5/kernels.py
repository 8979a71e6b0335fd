"""Exact integer convolution kernels for the simulator, on float64 BLAS.

Values are integers held in float64. A float64 sum of integer terms is exact while every
partial sum stays below 2^53 in magnitude; each kernel here keeps that bound (checked once,
when the weights are prepared) so the results are the exact integer results:

* **Winograd F(2x2, 3x3)** for 3x3 convolutions with stride 1, dilation 1, one group:
  16 matrix products per 2x2 output tile instead of 36 multiply-adds. The transforms are
  integer: the input transform ``B^T d B`` and the output transform ``A^T m A`` have entries
  0 and +-1, the filter transform uses ``2G`` (integer) instead of ``G`` (halves), so the
  result is exactly 4x the convolution and is divided by 4 (exact in binary). Bounds: the
  transformed input is at most ``4 |x|max``, the products summed over channels at most
  ``4 |x|max * sum_c |U|`` (``U`` the transformed filter, at most ``9 |w|max`` each), the
  output transform adds 9 of those; the kernel is used where that is below 2^53 (int16 x
  int16: up to ~25,000 input channels even when every weight is at the limit);
* **depthwise**: a sum of shifted products (no column matrix);
* **grouped**: per kernel tap one batched matrix product over the groups, accumulated (the
  column matrix never holds more than one copy of the input);
* **general** (strided, dilated, other kernel sizes): im2col over bands of ~512 output
  positions and one matrix product per band, so the column matrix stays in cache.

Matrix products (Gemm, MatMul, attention's batched MatMuls) are float64 BLAS products
(:func:`matmul_int`). On a CPU without int8 dot-product instructions (AVX2 only) float64 is
the fastest exact product: four int8 products on 8-bit halves cost more than one float64
product there (onnxruntime's exact u8 x u8 kernel runs at about the float32 rate; its u8 x s8
kernel saturates 16-bit pair sums, so is not exact for full-range halves).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["EXACT_LIMIT", "PreparedConv", "conv2d_int", "matmul_int"]

EXACT_LIMIT = 2.0**53  # integers below this are exact in float64
WINOGRAD_MIN_TILES = 32  # below (7x7 maps), reading its 16/9 as many weights costs more than it saves
_G2 = np.array([[2, 0, 0], [1, 1, 1], [1, -1, 1], [0, 0, 2]], np.float64)  # 2x Winograd's G for F(2, 3)


class PreparedConv:
    """A 2D convolution with its integer weights prepared once (the kernel chosen, the
    Winograd filter transform done); ``x_bound`` is the largest input magnitude (2^15 for int16)."""

    def __init__(
        self,
        w: np.ndarray,
        *,
        strides: Sequence[int] = (1, 1),
        pads: Sequence[int] = (0, 0, 0, 0),
        dilations: Sequence[int] = (1, 1),
        group: int = 1,
        x_bound: float = 2.0**15,
    ) -> None:
        self.w = np.asarray(w, np.float64)
        self.strides, self.pads, self.dilations = tuple(strides), tuple(pads), tuple(dilations)
        self.group = int(group)
        m, cg, kh, kw = self.w.shape
        terms = cg * kh * kw
        if terms * x_bound * max(float(np.abs(self.w).max(initial=0.0)), 1.0) >= EXACT_LIMIT:
            raise ValueError(f"a {terms}-term integer sum can exceed 2^53: not exact in float64")
        self.kind = "general"
        if self.group > 1 and cg == 1 and m == self.group:
            self.kind = "depthwise"
        elif self.group > 1:
            self.kind = "grouped"
            mg = m // self.group
            # [kh, kw, group, mg, cg]: one batched product per tap
            self.w_taps = np.ascontiguousarray(self.w.reshape(self.group, mg, cg, kh, kw).transpose(3, 4, 0, 1, 2))
        elif (kh, kw) == (3, 3) and self.strides == (1, 1) and self.dilations == (1, 1) and cg >= 16:
            u = _filter_transform(self.w).reshape(16, m, cg)
            bound = 9 * 4 * x_bound * float(np.abs(u).sum(axis=2).max(initial=0.0))
            if bound < EXACT_LIMIT:
                self.kind = "winograd"
                self.u = np.ascontiguousarray(u)
        if self.kind in ("general", "winograd") and ((kh, kw) != (1, 1) or self.strides != (1, 1)):
            self.w_matrix = self.w.reshape(m, -1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if self.kind == "winograd" and _tiles(x, self.pads) >= WINOGRAD_MIN_TILES:
            return _winograd(x, self.u, self.pads)
        if any(self.pads):
            pt, pl, pb, pr = self.pads
            x = np.pad(x, ((0, 0), (0, 0), (pt, pb), (pl, pr)))
        if self.kind == "depthwise":
            return self._depthwise(x)
        if self.kind == "grouped":
            return self._grouped(x)
        return self._general(x)  # also Winograd's layers on small maps (its weights: 16/9 as many to read)

    # ------------------------------------------------------------------ kernels on the padded input

    def _geometry(self, x: np.ndarray) -> tuple[int, int]:
        _, _, h, wd = x.shape
        _, _, kh, kw = self.w.shape
        (sh, sw), (dh, dw) = self.strides, self.dilations
        return (h - dh * (kh - 1) - 1) // sh + 1, (wd - dw * (kw - 1) - 1) // sw + 1

    def _window(self, x: np.ndarray, i: int, j: int, oh: int, ow: int) -> np.ndarray:
        (sh, sw), (dh, dw) = self.strides, self.dilations
        return x[:, :, i * dh : i * dh + sh * (oh - 1) + 1 : sh, j * dw : j * dw + sw * (ow - 1) + 1 : sw]

    def _depthwise(self, x: np.ndarray) -> np.ndarray:
        oh, ow = self._geometry(x)
        m, _, kh, kw = self.w.shape
        out = np.zeros((x.shape[0], m, oh, ow))
        tap = np.empty_like(out)
        for i in range(kh):
            for j in range(kw):
                np.multiply(self._window(x, i, j, oh, ow), self.w[:, 0, i, j][None, :, None, None], out=tap)
                out += tap
        return out

    def _grouped(self, x: np.ndarray) -> np.ndarray:
        oh, ow = self._geometry(x)
        n = x.shape[0]
        m, cg, kh, kw = self.w.shape
        g = self.group
        out = np.zeros((n, g, m // g, oh * ow))
        shifted = np.empty((n, g * cg, oh, ow))
        for i in range(kh):
            for j in range(kw):
                shifted[...] = self._window(x, i, j, oh, ow)
                out += np.matmul(self.w_taps[i, j], shifted.reshape(n, g, cg, oh * ow))
        return out.reshape(n, m, oh, ow)

    def _general(self, x: np.ndarray) -> np.ndarray:
        oh, ow = self._geometry(x)
        n, c = x.shape[:2]
        m, _, kh, kw = self.w.shape
        if not hasattr(self, "w_matrix"):  # 1x1, stride 1: the input is the column matrix
            return np.matmul(self.w.reshape(m, c), x.reshape(n, c, oh * ow)).reshape(n, m, oh, ow)
        (sh, sw), (dh, dw) = self.strides, self.dilations
        rows = max(1, -(-512 // ow))
        out = np.empty((n, m, oh, ow))
        cols = np.empty((n, c, kh, kw, min(rows, oh), ow))
        for r0 in range(0, oh, rows):
            r1 = min(oh, r0 + rows)
            band = cols[..., : r1 - r0, :]
            for i in range(kh):
                for j in range(kw):
                    top = r0 * sh + i * dh
                    band[:, :, i, j] = x[
                        :, :, top : top + sh * (r1 - r0 - 1) + 1 : sh, j * dw : j * dw + sw * (ow - 1) + 1 : sw
                    ]
            out[:, :, r0:r1] = np.matmul(self.w_matrix, band.reshape(n, c * kh * kw, -1)).reshape(n, m, r1 - r0, ow)
        return out


def _tiles(x: np.ndarray, pads: Sequence[int]) -> int:
    """The 2x2 output tiles of a 3x3, stride-1 convolution of ``x``."""
    n, _, h, wd = x.shape
    pt, pl, pb, pr = pads
    return n * -(-(h + pt + pb - 2) // 2) * -(-(wd + pl + pr - 2) // 2)


def _g2(parts: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``2G`` applied along one kernel axis: rows (2, 0, 0), (1, 1, 1), (1, -1, 1), (0, 0, 2)."""
    a, b, c = parts
    return [2 * a, a + b + c, a - b + c, 2 * c]


def _filter_transform(w: np.ndarray) -> np.ndarray:
    """``(2G) g (2G)^T`` of every 3x3 filter of ``w`` [m, c, 3, 3], as [4, 4, m, c]."""
    u = np.empty((4, 4, *w.shape[:2]))
    for q, col in enumerate(_g2([w[:, :, :, j] for j in range(3)])):  # along the kernel's width: [m, c, 3]
        for p, value in enumerate(_g2([col[:, :, i] for i in range(3)])):
            u[p, q] = value
    return u


def _winograd(x: np.ndarray, u: np.ndarray, pads: Sequence[int]) -> np.ndarray:
    """F(2x2, 3x3) on ``x`` [n, c, h, w] with the transformed filter ``u`` [16, m, c] (4x scaled),
    a band of tile rows at a time (~512 tiles: the transformed band stays in cache)."""
    n, c, h, wd = x.shape
    m = u.shape[1]
    pt, pl, pb, pr = pads
    oh, ow = h + pt + pb - 2, wd + pl + pr - 2
    th, tw = -(-oh // 2), -(-ow // 2)
    # channels first ([c, n, h, w]): a transformed band is then [16, c, tiles] as is
    xp = np.zeros((c, n, 2 * th + 2, 2 * tw + 2))
    xp[:, :, pt : pt + h, pl : pl + wd] = x.transpose(1, 0, 2, 3)
    out = np.empty((m, n, th, 2, tw, 2))
    rows = max(1, -(-512 // (n * tw)))
    cols = np.empty((4, c, n, 2 * rows + 2, tw))
    v = np.empty((4, 4, c, n, rows, tw))  # [row, column] of the tile
    t = np.empty((2, 4, m, n, rows, tw))
    for r0 in range(0, th, rows):
        nb = min(rows, th - r0)
        band = xp[:, :, 2 * r0 : 2 * r0 + 2 * nb + 2]
        e = [band[..., j : j + 2 * tw : 2] for j in range(4)]
        cb = cols[:, :, :, : 2 * nb + 2]  # B^T along the width
        np.subtract(e[0], e[2], out=cb[0])
        np.add(e[1], e[2], out=cb[1])
        np.subtract(e[2], e[1], out=cb[2])
        np.subtract(e[1], e[3], out=cb[3])
        vb = v[:, :, :, :, :nb] if nb < rows else v
        d = [cb[:, :, :, j : j + 2 * nb : 2] for j in range(4)]  # B^T along the height
        np.subtract(d[0], d[2], out=vb[0])
        np.add(d[1], d[2], out=vb[1])
        np.subtract(d[2], d[1], out=vb[2])
        np.subtract(d[1], d[3], out=vb[3])
        vm = vb.reshape(16, c, -1) if nb == rows else np.ascontiguousarray(vb).reshape(16, c, -1)
        prod = np.matmul(u, vm).reshape(4, 4, m, n, nb, tw)
        tb = t[:, :, :, :, :nb]  # A^T along the height
        np.add(prod[0], prod[1], out=tb[0])
        tb[0] += prod[2]
        np.subtract(prod[1], prod[2], out=tb[1])
        tb[1] -= prod[3]
        for a in range(2):  # A^T along the width
            y = out[:, :, r0 : r0 + nb, a, :, 0]
            np.add(tb[a, 0], tb[a, 1], out=y)
            y += tb[a, 2]
            y = out[:, :, r0 : r0 + nb, a, :, 1]
            np.subtract(tb[a, 1], tb[a, 2], out=y)
            y -= tb[a, 3]
    out *= 0.25  # the filter transform used 2G: exactly 4x the convolution
    return out.reshape(m, n, 2 * th, 2 * tw).transpose(1, 0, 2, 3)[:, :, :oh, :ow]


def conv2d_int(
    x: np.ndarray,
    w: np.ndarray,
    *,
    strides: Sequence[int] = (1, 1),
    pads: Sequence[int] = (0, 0, 0, 0),
    dilations: Sequence[int] = (1, 1),
    group: int = 1,
) -> np.ndarray:
    """2D convolution of float64 integer tensors, exact (weights prepared for this one call)."""
    x = np.asarray(x, np.float64)
    bound = max(float(np.abs(x).max(initial=0.0)), 1.0)
    return PreparedConv(w, strides=strides, pads=pads, dilations=dilations, group=group, x_bound=bound)(x)


def matmul_int(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` (numpy broadcasting) of float64 integer tensors, exact for reductions shorter than
    2^23 int16 x int16 terms. A 2D ``b`` (a weight) takes every row of ``a`` in one product;
    stacked operands (attention) are one BLAS product per matrix, no copies beyond numpy's."""
    if b.ndim == 2 and a.ndim > 2:
        return np.matmul(a.reshape(-1, a.shape[-1]), b).reshape(*a.shape[:-1], b.shape[-1])
    return np.matmul(a, b)
