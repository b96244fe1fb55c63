"""A first-order stand-in for ``sim_backends.plant.Plant`` (tests only): x follows gain·u with time
constant tau; a spring load cell reads F = k_load·x. Exact discretisation, so any dt gives the same
trajectory as many small ones."""

from __future__ import annotations

import math


class FirstOrderPlant:
    """τ·ẋ = g·u − x (x in µm, u in V), F = k_load·x (N), u clipped to ``u_range_v``."""

    def __init__(
        self,
        gain_um_per_v: float = 0.15,
        tau_s: float = 1e-3,
        u_range_v: tuple[float, float] = (-20.0, 120.0),
        k_load_n_per_um: float | None = 0.5,
    ) -> None:
        self.gain_um_per_v = gain_um_per_v
        self.tau_s = tau_s
        self._u_range_v = u_range_v
        self.k_load_n_per_um = k_load_n_per_um
        self.x_um = 0.0
        self.f_n = 0.0 if k_load_n_per_um is not None else math.nan
        self.u_stack_v = 0.0
        self.t_s = 0.0
        self.steps = 0

    @property
    def u_range_v(self) -> tuple[float, float]:
        return self._u_range_v

    def reset(self) -> None:
        self.x_um = self.u_stack_v = self.t_s = 0.0
        self.f_n = 0.0 if self.k_load_n_per_um is not None else math.nan

    def step(self, u_v: float, dt_s: float) -> None:
        lo, hi = self._u_range_v
        u = min(max(u_v, lo), hi)
        a = math.exp(-dt_s / self.tau_s)
        self.x_um = a * self.x_um + (1.0 - a) * self.gain_um_per_v * u
        self.u_stack_v = u
        self.t_s += dt_s
        self.steps += 1
        if self.k_load_n_per_um is not None:
            self.f_n = self.k_load_n_per_um * self.x_um
