"""Range-noise models and quantization (pure functions over arrays).

Units: metres and radians unless a name says ``_deg`` or ``_px``.
"""

from __future__ import annotations

import numpy as np

from scape_sim.scanner.rig import Noise


def laser_sigma(r: np.ndarray, cos_inc: np.ndarray, noise: Noise) -> np.ndarray:
    """Std (m) of the range noise of a laser-stripe head along the ray.

    r (n,) range (m); cos_inc (n,) cosine of the incidence angle (clipped at 0.1):
    ``sigma = range_sigma * (r / reference_range)**range_power / cos**incidence_power``.
    """
    c = np.clip(cos_inc, 0.1, 1.0)
    return noise.range_sigma * (r / noise.reference_range) ** noise.range_power / c ** noise.incidence_power


def nguyen_sigma_z(z: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Kinect v1 axial noise std (m), Nguyen, Izadi & Lovell 2012.

    z (n,) depth along the optical axis (m); theta (n,) incidence angle (rad):
    ``0.0012 + 0.0019 (z - 0.4)^2``, plus ``0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2``
    above 60 degrees.
    """
    s = 0.0012 + 0.0019 * (z - 0.4) ** 2
    th = np.minimum(theta, np.pi / 2 - 1e-3)
    extra = 0.0001 / np.sqrt(np.maximum(z, 1e-6)) * th ** 2 / (np.pi / 2 - th) ** 2
    return s + np.where(theta > np.radians(60.0), extra, 0.0)


def nguyen_sigma_lateral_px(theta: np.ndarray) -> np.ndarray:
    """Kinect v1 lateral noise std (pixels): ``0.8 + 0.035 theta / (pi/2 - theta)``."""
    th = np.minimum(theta, np.pi / 2 - 1e-3)
    return 0.8 + 0.035 * th / (np.pi / 2 - th)


def quantize_range(r: np.ndarray, step: float) -> np.ndarray:
    """Round ranges (m) to multiples of ``step`` (m); step 0 leaves them."""
    return r if step <= 0 else np.round(r / step) * step


def quantize_disparity(z: np.ndarray, focal_px: float, baseline: float, subpixel: int) -> np.ndarray:
    """Depth (m) after disparity quantization: ``d = f b / z`` rounded to 1/subpixel px."""
    fb = focal_px * baseline
    d = np.round(fb / z * subpixel) / subpixel
    return fb / np.maximum(d, 1.0 / subpixel)


# ------------------------------------------------------------- per-sample random draws
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        x = x + _GOLD
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))


def sample_key(seed: int | np.random.Generator) -> int:
    """A 64-bit key from an int seed or a numpy Generator (one draw from it)."""
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(0, 2**63))
    return int(np.random.default_rng(seed).integers(0, 2**63))


def cell_uniforms(key: int, head: np.ndarray, cell: np.ndarray, stream: int) -> np.ndarray:
    """Uniforms in [0, 1) that depend only on (key, head, grid cell, stream).

    head, cell (n,) int: each sample's head and flat grid index; ``stream`` names the
    effect (dropout, noise, ...). A counter-based hash (splitmix64), so a sample's
    draws do not depend on which other rays hit: the same seed gives the same noise
    on the same sample whatever else changed in the scene or the backend.
    """
    with np.errstate(over="ignore"):
        x = (np.asarray(cell, np.uint64) * np.uint64(0x100000001B3)
             + np.asarray(head, np.uint64) * np.uint64(0x9E3779B1) + np.uint64(stream) * np.uint64(0x632BE59BD9B4E019))
        x = _splitmix64(x ^ np.uint64(key))
    return (x >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def cell_normals(key: int, head: np.ndarray, cell: np.ndarray, stream: int) -> np.ndarray:
    """Standard normal draws per (key, head, cell, stream), Box-Muller on two hashed uniforms."""
    u1 = cell_uniforms(key, head, cell, 2 * stream + 1000)
    u2 = cell_uniforms(key, head, cell, 2 * stream + 1001)
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)
