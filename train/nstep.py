"""n-step returns for a batch of envs that all step together.

Each env keeps its last n (obs, action, reward). Once n rewards are in, the oldest start is emitted as
``(s_t, a_t, Σ_k γ^k r_{t+k}, s_{t+n}, γ^n)``; when an episode ends, every pending start is flushed with
the bootstrap discount γ^k (truncation: bootstrap from the final observation) or 0 (termination).
"""

from __future__ import annotations

import numpy as np


class NStepBuffer:
    def __init__(self, n: int, n_envs: int, obs_dim: int, gamma: float):
        self.n, self.n_envs, self.gamma = n, n_envs, gamma
        self.obs = np.zeros((n, n_envs, obs_dim), dtype=np.float32)
        self.action = np.zeros((n, n_envs), dtype=np.int64)
        self.reward = np.zeros((n, n_envs), dtype=np.float64)
        self.count = np.zeros(n_envs, dtype=np.int64)  # pending starts per env
        self.t = 0  # shared ring position

    def push(self, obs, action, reward, next_obs, terminated, truncated):
        """Record one batch step; returns transitions (obs, action, reward, next_obs, discount) to store."""
        n, g = self.n, self.gamma
        slot = self.t % n
        self.obs[slot], self.action[slot], self.reward[slot] = obs, action, reward
        self.count = np.minimum(self.count + 1, n)
        self.t += 1
        done = terminated | truncated
        out = []
        # Full windows of envs still running: the oldest start, bootstrapped γ^n from next_obs.
        full = np.flatnonzero((self.count == n) & ~done)
        if full.size:
            out.append(self._emit(full, n, next_obs, np.full(full.size, g**n)))
            self.count[full] -= 1
        # Finished envs: flush every pending start (k = its number of rewards).
        fin = np.flatnonzero(done)
        for k in range(1, n + 1):
            envs = fin[self.count[fin] >= k]
            if envs.size:
                disc = np.where(terminated[envs], 0.0, g**k)
                out.append(self._emit(envs, k, next_obs, disc))
        self.count[fin] = 0
        if not out:
            return None
        return tuple(np.concatenate(parts) for parts in zip(*out, strict=True))

    def _emit(self, envs: np.ndarray, k: int, next_obs: np.ndarray, discount: np.ndarray):
        """Transitions starting k steps back (k rewards) for the given envs."""
        n, g = self.n, self.gamma
        start = (self.t - k) % n
        ret = np.zeros(envs.size)
        for j in range(k):
            ret += g**j * self.reward[(start + j) % n, envs]
        return (self.obs[start, envs], self.action[start, envs], ret.astype(np.float32), next_obs[envs],
                discount.astype(np.float32))

    def state_dict(self) -> dict:
        return {"obs": self.obs.copy(), "action": self.action.copy(), "reward": self.reward.copy(),
                "count": self.count.copy(), "t": self.t}

    def load_state_dict(self, d: dict) -> None:
        self.obs[:], self.action[:], self.reward[:] = d["obs"], d["action"], d["reward"]
        self.count[:], self.t = d["count"], int(d["t"])
