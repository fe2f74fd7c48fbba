"""Tolerances for comparing two float32 computations of the same value, from float32 error bounds.

Two float32 computations of one quantity that differ only in the order of their operations
(another chunking or batch size, torch against onnxruntime, or another CPU instruction set:
oneDNN, MKL and onnxruntime's MLAS pick AVX-512 or AVX2 kernels with other blockings and other
use of fused multiply-add) differ by their rounding errors, and by nothing else. Fixed tiny
tolerances (``< 1e-6``) guess at that size; one CPU passes, the next (an AVX-512 Xeon: 1.19e-6)
fails. The size follows from the arithmetic instead:

- One float32 rounding has relative error at most u = eps32 / 2 = 2**-24 (eps32 = 1.19e-7).
- A sum or dot product of n terms computed in float32 has error at most about n u sum|terms|
  (the classical worst case), and in practice grows like sqrt(n) u sum|terms|: the rounding
  errors of real kernels behave like independent zero-mean variables (Higham & Mary, "A new
  approach to probabilistic rounding error analysis", SIAM J. Sci. Comput. 2019: lambda sqrt(n)
  u with lambda a small constant, holding with high probability).
- A network of L layers adds about one such error per layer, each relative to its activations,
  which normalisations keep at the magnitude of the outputs.

Hence, for values of magnitude ``scale`` (the largest |reference| unless the caller knows a
better one) after L layers whose longest reduction has n terms:

    tol = K * L * sqrt(n) * eps32 * scale

K = 4 covers the difference of two computations (both err, so twice the bound of one) and,
twice again, lambda and the growth through the nonlinearities between the reductions. Measured
on this project's machine (an AVX-512 Xeon, and the same with DNNL_MAX_CPU_ISA=AVX2
MKL_ENABLE_INSTRUCTIONS=AVX2 ATEN_CPU_CAPABILITY=avx2; torch 2.13 CPU, onnxruntime 1.32), the
largest difference was 4.2 % of its bound (a translator step, onnxruntime against torch) and
most stay under 2 %; a real bug (a dropped state term, a wrong phase, a batch row that leaks
into another) misses them by orders of magnitude. scripts/test.sh runs these comparisons under
both instruction sets.
"""

from __future__ import annotations

import math

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 2**-23 = 1.19e-7: float32's unit in the last place at 1
K_SLACK = 4.0


def f32_tol(*, n: int, layers: int = 1, scale: float = 1.0) -> float:
    """The tolerance for two float32 computations of one value (see the module docstring).

    n: the longest reduction (terms summed into one output) in one layer; layers: how many such
    layers the error goes through; scale: the magnitude of the compared values.
    """
    if n < 1 or layers < 1 or not scale >= 0:
        raise ValueError(f"f32_tol: n and layers must be >= 1 and scale >= 0, got {n}, {layers}, {scale}")
    return K_SLACK * layers * math.sqrt(n) * EPS32 * scale


def torch_reductions(*modules, positions: int = 1) -> dict:
    """``n`` and ``layers`` for ``f32_tol`` of the networks ``modules`` (torch), read off them.

    n: the longest sum one output of a layer takes (a Linear's inputs, a Conv1d's inputs times
    its kernel, an attention's width), or ``positions`` where a layer sums over time (retention,
    attention); layers: how many such layers there are (all of them, as if in one chain: an
    upper bound where branches run side by side).
    """
    import torch.nn as nn

    n, layers = int(positions), 0
    for module in modules:
        for m in module.modules():
            if isinstance(m, nn.Linear):
                n, layers = max(n, m.in_features), layers + 1
            elif isinstance(m, nn.Conv1d):
                n = max(n, m.in_channels // m.groups * m.kernel_size[0])
                layers += 1
            elif isinstance(m, nn.MultiheadAttention):
                n, layers = max(n, m.embed_dim), layers + 1
    return {"n": n, "layers": max(layers, 1)}


def _np(a) -> np.ndarray:
    if hasattr(a, "detach"):  # a torch tensor, without importing torch here
        a = a.detach().cpu().numpy()
    return np.asarray(a, np.float64)


def max_abs_diff(actual, expected) -> float:
    """max |actual - expected| over all elements, in float64."""
    a, b = _np(actual), _np(expected)
    assert a.shape == b.shape, f"shapes differ: {a.shape} vs {b.shape}"
    return float(np.abs(a - b).max())


def assert_f32_close(
    actual, expected, *, n: int, layers: int = 1, scale: float | None = None, what: str = ""
):
    """Assert max |actual - expected| <= f32_tol(n, layers, scale); scale defaults to max |expected|.

    Returns the measured difference, for tests that also want a lower bound elsewhere.
    """
    b = _np(expected)
    s = float(np.abs(b).max()) if scale is None else float(scale)
    tol = f32_tol(n=n, layers=layers, scale=s)
    err = max_abs_diff(actual, b)
    assert err <= tol, (
        f"{what or 'values'} differ by {err:.3g} > float32 bound {tol:.3g} "
        f"(n={n}, layers={layers}, scale={s:.3g})"
    )
    return err
