"""Deterministic procedural 3D value noise (fBm) for surface texture and density fields.

Written here because no installed library offers seeded, vectorised 3D noise."""

from __future__ import annotations

import numpy as np

_M = np.uint64(0xFFFFFFFF)


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) per integer lattice point (a 64-bit integer mix)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B1) ^ iy.astype(np.uint64) * np.uint64(0x85EBCA77)
             ^ iz.astype(np.uint64) * np.uint64(0xC2B2AE3D) ^ np.uint64(seed & 0xFFFFFFFF) * np.uint64(0x27D4EB2F))  # fmt: skip
        h ^= h >> np.uint64(15)
        h *= np.uint64(0x2C1B3C6D)
        h ^= h >> np.uint64(12)
        h *= np.uint64(0x297A2D39)
        h ^= h >> np.uint64(15)
    return (h & _M).astype(np.float64) / 4294967296.0


def value_noise(p: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth noise in [0, 1) at points ``p`` (N, 3) with feature size ``scale`` metres."""
    q = np.asarray(p, dtype=np.float64) / scale
    i = np.floor(q)
    f = q - i
    f = f * f * (3 - 2 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(q))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += wx * wy * wz * _hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def fbm(p: np.ndarray, scale: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of ``octaves`` value-noise layers (each half the size), normalised to ~[0, 1]."""
    total = np.zeros(len(p))
    amp, norm, s = 1.0, 0.0, scale
    for o in range(octaves):
        total += amp * value_noise(p, s, seed + 1013 * o)
        norm += amp
        amp *= 0.5
        s *= 0.5
    return total / norm
