"""A Gymnasium environment that fails on purpose, for the host backend's failure tests:
``env.gym_id = "host_env.testing:Faulty-v0"`` with ``gym_kwargs = { fail_at = K, mode = "raise" | "hang" | "exit" }``
raises, sleeps for an hour, or exits with status 3 at its K-th step (counted over all its episodes);
``mode = "unpicklable"`` holds an open pipe, which pickle cannot save (checkpoints are refused). Otherwise a 3-dimensional random walk pushed by a 1-dimensional action; reward -|x|_1."""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np


class Faulty(gym.Env):
    def __init__(self, fail_at: int = -1, mode: str = "raise"):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.fail_at, self.mode, self.steps = int(fail_at), mode, 0
        self.x = np.zeros(3, np.float32)
        if mode == "unpicklable":
            self.pipe = os.pipe()
            self.reader = os.fdopen(self.pipe[0], "rb")

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.normal(size=3).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.steps += 1
        if self.steps == self.fail_at:
            self._fault()
        self.x = (self.x + float(action[0])).astype(np.float32)
        return self.x.copy(), float(-np.abs(self.x).sum()), False, False, {}

    def _fault(self):
        if self.mode == "raise":
            raise RuntimeError(f"injected fault at step {self.steps}")
        if self.mode == "hang":
            time.sleep(3600)
        if self.mode == "exit":
            os._exit(3)
        raise ValueError(f"unknown mode {self.mode!r}")


gym.register(id="Faulty-v0", entry_point=Faulty)
