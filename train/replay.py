"""Proportional prioritized replay (Schaul et al. 2016) on a vectorised numpy sum-tree.

The tree is one array of size 2·C (C a power of two): leaves at [C, 2C), node i holds the sum of its
children 2i and 2i+1, the root is node 1. Batched updates recompute each touched ancestor level by level
(duplicates are harmless: a parent is always recomputed from its children); batched sampling descends all
queries together, one level per numpy step.
"""

from __future__ import annotations

import numpy as np


class SumTree:
    """Sums of non-negative priorities with O(log C) batched update and prefix-sum search."""

    def __init__(self, capacity: int):
        self.capacity = 1 << max(1, int(np.ceil(np.log2(max(capacity, 2)))))
        self.tree = np.zeros(2 * self.capacity)
        self.depth = int(np.log2(self.capacity))

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def update(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        idx = np.asarray(indices, dtype=np.int64) + self.capacity
        self.tree[idx] = priorities
        for _ in range(self.depth):
            idx = np.unique(idx >> 1)
            self.tree[idx] = self.tree[2 * idx] + self.tree[2 * idx + 1]

    def get(self, indices: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(indices, dtype=np.int64) + self.capacity]

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """Leaf index i with cumsum[i−1] ≤ prefix < cumsum[i], for each query."""
        node = np.ones(len(prefix), dtype=np.int64)
        value = np.asarray(prefix, dtype=np.float64).copy()
        for _ in range(self.depth):
            left = 2 * node
            left_sum = self.tree[left]
            go_right = value >= left_sum
            value = np.where(go_right, value - left_sum, value)
            node = np.where(go_right, left + 1, left)
        return node - self.capacity


class PrioritizedReplay:
    """Ring buffer of n-step transitions with proportional priorities p = (|δ| + ε)^α."""

    def __init__(self, capacity: int, obs_dim: int, alpha: float, eps: float, rng: np.random.Generator):
        self.capacity = capacity
        self.alpha = alpha
        self.eps = eps
        self.rng = rng
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros(capacity, dtype=np.int64)
        self.reward = np.zeros(capacity, dtype=np.float32)
        #: γ^k of the bootstrap term (0 for terminal transitions).
        self.discount = np.zeros(capacity, dtype=np.float32)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0
        self.pos = 0
        self.size = 0

    def add(self, obs, action, reward, next_obs, discount) -> None:
        n = len(action)
        if n == 0:
            return
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.action[idx] = action
        self.reward[idx] = reward
        self.next_obs[idx] = next_obs
        self.discount[idx] = discount
        self.tree.update(idx, np.full(n, self.max_priority**self.alpha))
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """Stratified proportional sample: returns (indices, importance weights normalised to max 1)."""
        total = self.tree.total
        bounds = np.linspace(0.0, total, batch_size + 1)
        prefix = bounds[:-1] + self.rng.random(batch_size) * np.diff(bounds)
        idx = np.minimum(self.tree.find(np.minimum(prefix, np.nextafter(total, 0))), self.size - 1)
        prob = self.tree.get(idx) / total
        weights = (self.size * prob) ** (-beta)
        return idx, (weights / weights.max()).astype(np.float32)

    def update_priorities(self, indices: np.ndarray, td_abs: np.ndarray) -> None:
        p = np.abs(td_abs) + self.eps
        self.max_priority = max(self.max_priority, float(p.max()))
        self.tree.update(indices, p**self.alpha)

    def state_dict(self) -> dict:
        n = self.size
        return {
            "obs": self.obs[:n].copy(), "next_obs": self.next_obs[:n].copy(), "action": self.action[:n].copy(),
            "reward": self.reward[:n].copy(), "discount": self.discount[:n].copy(),
            "priorities": self.tree.get(np.arange(n)), "max_priority": self.max_priority,
            "pos": self.pos, "size": self.size,
        }

    def load_state_dict(self, d: dict) -> None:
        n = int(d["size"])
        self.obs[:n], self.next_obs[:n] = d["obs"], d["next_obs"]
        self.action[:n], self.reward[:n], self.discount[:n] = d["action"], d["reward"], d["discount"]
        self.tree = SumTree(self.capacity)
        if n:
            self.tree.update(np.arange(n), d["priorities"])
        self.max_priority, self.pos, self.size = float(d["max_priority"]), int(d["pos"]), n
