"""sin and cos as compiled polynomials: the same numbers on every CPU, and loops that vectorise.

libm's sin / cos are opaque calls (they keep a loop scalar) whose implementation the C
library picks by CPU at load time. These polynomials (Cody-Waite reduction by pi/2, Cephes
minimax on [-pi/4, pi/4]) are fixed-order IEEE arithmetic compiled without fast-math, so
they round the same way everywhere, and inline into the kernels that use them: the particle
filter's residual loop and the planner's rollouts. Absolute error <= 4e-16 + 4e-17 |a|
(measured to |a| = 1e12, i.e. below one ulp of the argument itself), non-finite for
non-finite a.
"""

from __future__ import annotations

import math

import numpy as np

from riskmpc.jit import jit

_TWO_OVER_PI = 2.0 / math.pi
_PIO2 = (1.5707963267341256, 6.077100506506192e-11, 2.0222662487959506e-21)
_SIN = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
        -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
        2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)


@jit(inline=True)
def _quadrant(a: float) -> tuple[float, float, float]:
    """``(k, sin r, cos r)`` with ``a = r + n pi / 2``, ``|r| <= pi / 4``, ``k = n mod 4``."""
    n = math.floor(a * _TWO_OVER_PI + 0.5)
    r = ((a - n * _PIO2[0]) - n * _PIO2[1]) - n * _PIO2[2]
    z = r * r
    s, c = _SIN, _COS
    sin_r = r + r * z * (((((s[0] * z + s[1]) * z + s[2]) * z + s[3]) * z + s[4]) * z + s[5])
    cos_r = 1.0 - 0.5 * z + z * z * (((((c[0] * z + c[1]) * z + c[2]) * z + c[3]) * z
                                      + c[4]) * z + c[5])
    return n - 4.0 * math.floor(0.25 * n), sin_r, cos_r


@jit(inline=True)
def sin(a: float) -> float:
    """``sin a`` (absolute error <= 4e-16 + 4e-17 |a|)."""
    k, sin_r, cos_r = _quadrant(a)
    v = cos_r if (k == 1.0 or k == 3.0) else sin_r
    return -v if k >= 2.0 else v


@jit(inline=True)
def cos(a: float) -> float:
    """``cos a`` (absolute error <= 4e-16 + 4e-17 |a|)."""
    k, sin_r, cos_r = _quadrant(a)
    v = sin_r if (k == 1.0 or k == 3.0) else cos_r
    return -v if (k == 1.0 or k == 2.0) else v


@jit
def sin_cos_array(a):
    """``(sin a, cos a)`` of every entry of the 1-D float array ``a``: two ``(n,)`` arrays."""
    s, c = np.empty(a.shape[0]), np.empty(a.shape[0])
    for i in range(a.shape[0]):
        s[i], c[i] = sin(a[i]), cos(a[i])
    return s, c
