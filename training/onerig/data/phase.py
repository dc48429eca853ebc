"""Local motion phase (thesis 4.1.3), from per-key-joint contact block functions.

G(t) = 1 while the joint touches its target. Steps:
  1. z-score G in a sliding window of 2*HALF_WINDOW+1 frames centred at t, edges padded with
     edge values; a window with sigma = 0 uses sigma = 1            (thesis eq. 1)
  2. order-3 Butterworth low-pass, cutoff 0.1 (of Nyquist), zero-phase (filtfilt)  (eq. 2)
  3. Theta = (delta sin G_B, delta cos G_B), delta x(t) = x(t) - x(t-1), delta at t=0 is 0.
The thesis's eq. 3 as printed multiplies each delta by sin/cos(G_B) again; the author's code
and the product use the plain deltas. form="eq3" gives the printed variant for comparison.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import butter, filtfilt

HALF_WINDOW = 15  # "W = 30 frames centred at t": t-15 .. t+15
ORDER, CUTOFF = 3, 0.1


def zscore_window(g: np.ndarray, half: int = HALF_WINDOW, axis: int = -2) -> np.ndarray:
    """Sliding-window z-score along `axis` (frames). g [..., T, K] float."""
    size = 2 * half + 1
    mean = uniform_filter1d(g, size, axis=axis, mode="nearest")
    sq = uniform_filter1d(g * g, size, axis=axis, mode="nearest")
    std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    # binary windows have std 0 exactly or >= ~0.18, so 1e-6 only catches rounding noise
    std = np.where(std < 1e-6, 1.0, std)
    return (g - mean) / std


def butterworth(x: np.ndarray, axis: int = -2) -> np.ndarray:
    b, a = butter(ORDER, CUTOFF)
    return filtfilt(b, a, x, axis=axis)


def local_phase(contacts: np.ndarray, form: str = "delta") -> np.ndarray:
    """contacts [..., T, K] (bool/0-1) -> phase [..., T, 2K] laid out (dsin, dcos) per key joint."""
    g = contacts.astype(np.float64)
    gb = butterworth(zscore_window(g))
    s, c = np.sin(gb), np.cos(gb)
    ds = np.diff(s, axis=-2, prepend=s[..., :1, :])
    dc = np.diff(c, axis=-2, prepend=c[..., :1, :])
    if form == "eq3":
        ds, dc = ds * s, dc * c
    elif form != "delta":
        raise ValueError(f"unknown phase form {form!r}")
    return np.stack([ds, dc], -1).reshape(g.shape[:-1] + (2 * g.shape[-1],))
