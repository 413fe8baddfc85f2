"""Counter-based random numbers: every draw is a pure function of (env seed, episode, step, stream, slot).

This is what lets a batch of N worlds be stepped in one numpy call and still match N independently
seeded single environments draw for draw: no env consumes another env's random stream, and the numbers
an env sees do not depend on how many other envs run beside it. The mixer is SplitMix64's finaliser.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TO_UNIT = 2.0**-53

#: Stream tags: independent sequences per purpose.
STREAM_RESET = 1
STREAM_NOISE = 2
STREAM_BALLS = 3


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def seed_keys(seeds: np.ndarray | list[int] | int) -> np.ndarray:
    """Turn user seeds (any Python ints, reduced mod 2⁶⁴) into 64-bit keys, shape (N,)."""
    arr = np.atleast_1d(np.asarray(seeds, dtype=object))
    return _mix(np.array([int(s) % 2**64 for s in arr], dtype=np.uint64))


def derive(keys: np.ndarray, *parts: int | np.ndarray) -> np.ndarray:
    """Child keys of ``keys`` (N,) for the given counters (each an int or an (N,) integer array)."""
    h = np.asarray(keys, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for part in parts:
            h = _mix(h + _GOLDEN + np.asarray(part).astype(np.uint64))
    return h


def uniform(keys: np.ndarray, n: int) -> np.ndarray:
    """Uniform floats in [0, 1), shape (N, n): slot j of key k is fixed by (k, j)."""
    with np.errstate(over="ignore"):
        h = _mix(np.asarray(keys, dtype=np.uint64)[:, None] + _GOLDEN * np.arange(1, n + 1, dtype=np.uint64))
    return (h >> _S11).astype(np.float64) * _TO_UNIT


def normal(keys: np.ndarray, n: int) -> np.ndarray:
    """Standard normal floats, shape (N, n), by Box–Muller on two uniforms per pair."""
    m = (n + 1) // 2
    return _box_muller(uniform(keys, 2 * m), m, n)


def _box_muller(u: np.ndarray, m: int, n: int) -> np.ndarray:
    """n normals per row from the 2·m uniforms per row of ``u`` (numpy's sqrt, log1p, cos, sin)."""
    r = np.sqrt(-2.0 * np.log1p(-u[:, :m]))  # 1 − u ∈ (0, 1]: never log(0)
    ang = 2.0 * np.pi * u[:, m:]
    return np.concatenate([r * np.cos(ang), r * np.sin(ang)], axis=1)[:, :n]


# The same functions for one key, on Python ints (exact modular arithmetic: equal to the numpy versions).
_MASK = (1 << 64) - 1
_GOLDEN_INT, _M1_INT, _M2_INT = int(_GOLDEN), int(_M1), int(_M2)


def _mix_int(z: int) -> int:
    z = ((z ^ (z >> 30)) * _M1_INT) & _MASK
    z = ((z ^ (z >> 27)) * _M2_INT) & _MASK
    return z ^ (z >> 31)


def derive_one(key: int, *parts: int) -> int:
    """:func:`derive` of one key with non-negative int counters, as a Python int."""
    h = key
    for part in parts:
        h = _mix_int((h + _GOLDEN_INT + part) & _MASK)
    return h


def uniform_one(key: int, n: int) -> list[float]:
    """:func:`uniform` of one key: n floats in [0, 1) (a 53-bit integer times 2⁻⁵³ is exact)."""
    return [(_mix_int((key + _GOLDEN_INT * j) & _MASK) >> 11) * _TO_UNIT for j in range(1, n + 1)]


def normal_one(key: int, n: int) -> np.ndarray:
    """:func:`normal` of one key, shape (1, n): the uniforms from :func:`uniform_one` (equal to numpy's),
    the transcendental functions still numpy's on the same (1, 2·m) array, so the draws are identical."""
    m = (n + 1) // 2
    return _box_muller(np.array([uniform_one(key, 2 * m)]), m, n)
