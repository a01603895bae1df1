"""The replay buffer: a preallocated ring of transitions as torch tensors.

Preallocated so that sampling many batches at once is one ``randint`` and one gather per
field, with no Python per transition.  It lives on the CPU whatever ``MBRLConfig.device``: the
agent moves each sampled chunk of batches to the device (one copy per chunk, none on the CPU).
"""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Preallocated ring buffer of transitions (obs, action, reward, next_obs) as torch tensors."""

    KEYS = ("obs", "action", "reward", "next_obs")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, dtype=torch.float64):
        self.capacity = int(capacity)
        self.obs = torch.zeros(self.capacity, obs_dim, dtype=dtype)
        self.action = torch.zeros(self.capacity, action_dim, dtype=dtype)
        self.reward = torch.zeros(self.capacity, dtype=dtype)
        self.next_obs = torch.zeros(self.capacity, obs_dim, dtype=dtype)
        # Whether one RK2 step of the exact dynamics can follow the transition (see
        # MBRLConfig.followable_only); True unless the agent says otherwise.
        self.followable = torch.ones(self.capacity, dtype=torch.bool)
        self.ptr = 0  # next slot to write
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward, next_obs, followable=None) -> None:
        """Add a batch of transitions (N, ...) (numpy or torch); overwrites the oldest when full."""
        data = [torch.as_tensor(np.asarray(x), dtype=self.obs.dtype) for x in (obs, action, reward, next_obs)]
        n = data[0].shape[0]
        if n == 0:
            return
        ok = torch.ones(n, dtype=torch.bool) if followable is None else torch.as_tensor(np.asarray(followable, bool))
        if n > self.capacity:  # only the newest `capacity` survive
            data = [x[-self.capacity:] for x in data]
            ok = ok[-self.capacity:]
            n = self.capacity
        idx = (self.ptr + torch.arange(n)) % self.capacity
        for key, x in zip(self.KEYS, data):
            getattr(self, key)[idx] = x.reshape(getattr(self, key)[idx].shape)
        self.followable[idx] = ok
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample_indices(self, n_batches: int, batch_size: int, generator: torch.Generator,
                       followable_only: bool = False) -> torch.Tensor:
        """(n_batches, batch_size) uniform indices with replacement; with ``followable_only``
        uniform over the followable transitions (over all of them while there is none)."""
        if followable_only:
            good = torch.nonzero(self.followable[: self.size]).squeeze(1)
            if 0 < len(good) < self.size:
                return good[torch.randint(len(good), (n_batches, batch_size), generator=generator)]
        return torch.randint(self.size, (n_batches, batch_size), generator=generator)

    def unfollowable_count(self) -> int:
        return int((~self.followable[: self.size]).sum())

    def in_order(self) -> dict[str, torch.Tensor]:
        """The stored transitions, oldest first."""
        if self.size < self.capacity:
            sl = slice(0, self.size)
            return {k: getattr(self, k)[sl] for k in self.KEYS}
        order = (self.ptr + torch.arange(self.capacity)) % self.capacity
        return {k: getattr(self, k)[order] for k in self.KEYS}

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k)[: self.size].clone() for k in self.KEYS},
                "followable": self.followable[: self.size].clone(),
                "ptr": self.ptr, "size": self.size, "capacity": self.capacity}

    def load_state_dict(self, d: dict) -> None:
        if int(d["capacity"]) != self.capacity:
            raise ValueError(f"replay capacity in checkpoint {d['capacity']} != {self.capacity}")
        self.size, self.ptr = int(d["size"]), int(d["ptr"])
        for k in self.KEYS:
            getattr(self, k)[: self.size] = d[k]
        self.followable[:] = True  # checkpoints from before followable_only: all followable
        if "followable" in d:
            self.followable[: self.size] = d["followable"]
