"""A small, fast, real Gymnasium env that follows SST's env <-> library contract.

Tests of the runner, the acquisition loop, the policy and the scripts use it, so they
run without PyBullet. Importing this module registers ``sst_test/ToyPour-v0``. The
cost is bimodal, like pouring: a left and a right pour, placed by the cup's radius and
height, both succeed.
"""

from __future__ import annotations

import json
import os
import time

import gymnasium
import numpy as np
from gymnasium import spaces

ENV_ID = "sst_test/ToyPour-v0"

#: name -> (radius, height) in metres.
OBJECTS: dict[str, tuple[float, float]] = {
    "cup_a": (0.030, 0.080),
    "cup_b": (0.040, 0.100),
    "cup_c": (0.050, 0.090),
    "cup_d": (0.035, 0.120),
    "cup_e": (0.045, 0.070),
    "cup_f": (0.038, 0.095),
}
PSI_LOW = np.array([-0.12, -0.12, 0.0, -0.12, -0.12, 0.0])
PSI_HIGH = np.array([0.12, 0.12, 0.18, 0.12, 0.12, 0.18])


def targets(name: str) -> np.ndarray:
    """The two ideal controls (left, right) of an object, `2 x 6`."""
    r, h = OBJECTS[name]
    return np.array([[s * r, 0.0, h, 2 * s * r, 0.0, 0.6 * h] for s in (-1.0, 1.0)])


def toy_cost(name: str, psi: np.ndarray) -> float:
    """Cost in [0, 1]: 1 minus a Gaussian bump around the nearest ideal control."""
    d2 = ((targets(name) - np.asarray(psi)) ** 2).sum(-1).min()
    return float(1.0 - np.exp(-d2 / (2 * 0.05**2)))


class ToyPourEnv(gymnasium.Env):
    """One-step toy pouring env (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        *,
        n_points: int = 64,
        sleep_s: float = 0.0,
        log_path: str | None = None,
        crash_above_x: float | None = None,
        raise_above_x: float | None = None,
        anomaly_below_x: float | None = None,
        build_s: float = 0.0,
        cost_noise: float = 0.0,
    ) -> None:
        if build_s:
            time.sleep(build_s)  # (a slow env to build, as PyBullet's are)
        self.n_points = n_points
        self.sleep_s = sleep_s
        self.log_path = log_path
        self.crash_above_x = crash_above_x
        self.raise_above_x = raise_above_x
        self.anomaly_below_x = anomaly_below_x
        self.cost_noise = cost_noise  # (the std of a uniform draw added to the cost, seeded by the reset: a noisy env)
        self.observation_space = spaces.Box(-1.0, 1.0, (n_points, 3), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (6,), dtype=np.float32)
        self.psi_low, self.psi_high = PSI_LOW.copy(), PSI_HIGH.copy()
        self.objects = tuple(OBJECTS)
        self.instance = f"{os.getpid()}-{id(self)}"
        self._name = self.objects[0]
        self._seed: int | None = None

    def psi_to_action(self, psi: np.ndarray) -> np.ndarray:
        return 2 * (np.asarray(psi) - self.psi_low) / (self.psi_high - self.psi_low) - 1

    def action_to_psi(self, action: np.ndarray) -> np.ndarray:
        return self.psi_low + (np.asarray(action, dtype=np.float64) + 1) / 2 * (self.psi_high - self.psi_low)

    def demonstrations(self, name: str) -> np.ndarray:
        return targets(name) + 0.004

    def cloud(self, name: str, rng: np.random.Generator) -> np.ndarray:
        r, h = OBJECTS[name]
        a = rng.uniform(0, 2 * np.pi, self.n_points)
        z = rng.uniform(0, h, self.n_points)
        return np.stack([r * np.cos(a), r * np.sin(a), z], -1).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obj = (options or {}).get("object", 0)
        self._name = self.objects[obj] if isinstance(obj, int) else obj
        self._seed = seed
        r, h = OBJECTS[self._name]
        info = {"name": self._name, "features": {"radius": r, "height": h}}
        return self.cloud(self._name, self.np_random), info

    def step(self, action):
        psi = self.action_to_psi(action)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if self.crash_above_x is not None and psi[0] > self.crash_above_x:
            os._exit(3)
        if self.raise_above_x is not None and psi[0] > self.raise_above_x:
            raise ValueError(f"simulated failure at x1={psi[0]:.3f}")
        cost = toy_cost(self._name, psi)
        if self.cost_noise:
            cost += self.cost_noise * float(self.np_random.uniform(-1.0, 1.0)) * 3**0.5
        if self.log_path is not None:
            line = json.dumps({"object": self._name, "seed": self._seed, "instance": self.instance}) + "\n"
            fd = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
            try:
                os.write(fd, line.encode())
                os.fsync(fd)
            finally:
                os.close(fd)
        obs = self.cloud(self._name, self.np_random)
        info = {"name": self._name, "cost": cost, "instance": self.instance}
        if self.anomaly_below_x is not None and psi[0] < self.anomaly_below_x:
            # a simulator failure, as the real envs flag one: an implausible cost, flagged
            cost = 14.0
            info.update(cost=cost, anomaly=True, anomaly_reason=f"x1={psi[0]:.3f} below {self.anomaly_below_x}")
        return obs, -cost, True, False, info


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:ToyPourEnv")
