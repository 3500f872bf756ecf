"""Edit-friendly DDPM inversion (Huberman-Spiegelglas, Kligler and Michaeli, CVPR 2024) on diffusers' DDIM.

The noise schedule and the reverse step are diffusers' :class:`~diffusers.DDIMScheduler`, configured from the
weights' ``scheduler/scheduler_config.json`` (or :data:`~.loading.MVDREAM_SCHEDULER_CONFIG` for the original
``.pt`` checkpoint): ``set_timesteps(K)`` gives the sub-schedule t_1 > … > t_K and ``step(ε̂, t, x_t, eta=1,
variance_noise=z)`` is the DDPM reverse step (DDIM's eq. 12 with η = 1, i.e. σ_t of its eq. 16):

* x̂₀ = (x_t − √(1 − ᾱ_t) ε̂)/√ᾱ_t;  μ_t(x_t, ε̂) = √ᾱ_prev · x̂₀ + √(1 − ᾱ_prev − σ_t²) · ε̂;
* σ_t² = (1 − ᾱ_prev)/(1 − ᾱ_t) · (1 − ᾱ_t/ᾱ_prev);  x_prev = μ_t + σ_t z_t.

Nothing here re-derives betas, spacing or σ: ᾱ and σ_t are read back from the scheduler.

Inversion (paper § 3): draw every x_{t_i} = √ᾱ_{t_i} x₀ + √(1 − ᾱ_{t_i}) ε̃_i with **independent** ε̃_i (eq. 6,
``scheduler.add_noise``: this is what makes the noise maps "edit friendly"), then solve the reverse step for
the noise map z_t = (x_{t−1} − μ_t)/σ_t (eq. 7). Sampling with the same prompt and these z_t reproduces x₀; the
stored trajectory is re-derived by the very ``step`` call the sampler makes, so inversion and sampling see
the same floats.

The last step's noise map (t_K → x₀): the reference (``inbarhub/DDPM_inversion``) sets it to zero, so its
reconstruction ends at μ_{t_K} rather than x₀. Here it is kept by default (``zero_last_noise=False``), which
makes the reconstruction exact up to float rounding; ``zero_last_noise=True`` is the reference's reading.
All arithmetic is float32 (the scheduler's ``alphas_cumprod``) whatever dtype the network runs in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
import torch


def _config_dict(config: Any) -> dict[str, Any]:
    """A plain dict from a diffusers scheduler, its ``config`` (FrozenDict) or a dict."""
    config = getattr(config, "config", config)
    if isinstance(config, Mapping):
        return dict(config)
    raise ValueError(f"scheduler must be a diffusers scheduler or its config dict, got {type(config).__name__}")


def ddim_scheduler(config: Any) -> Any:
    """A fresh :class:`diffusers.DDIMScheduler` from a scheduler config (MVDream's is DDIM already; SD 2.1's
    PNDM config carries the same training schedule). ε-prediction only (MVDream's UNet predicts ε)."""
    from diffusers import DDIMScheduler

    cfg = _config_dict(config)
    prediction = cfg.get("prediction_type", "epsilon")
    if prediction != "epsilon":
        raise ValueError(f"scheduler prediction_type must be 'epsilon' (MVDream is ε-prediction), got {prediction!r}")
    kind = cfg.get("beta_schedule", "scaled_linear")
    if kind not in ("scaled_linear", "linear", "squaredcos_cap_v2"):
        raise ValueError(f"beta_schedule must be 'scaled_linear', 'linear' or 'squaredcos_cap_v2', got {kind!r}")
    return DDIMScheduler.from_config({k: v for k, v in cfg.items() if not k.startswith("_")})


@dataclass(frozen=True)
class NoiseSchedule:
    """The training noise schedule (a scheduler config) from which K-step schedules are cut."""

    config: dict[str, Any]

    @staticmethod
    def from_config(config: Any) -> "NoiseSchedule":
        """From a diffusers scheduler config (dict-like); checked by building the scheduler once."""
        cfg = _config_dict(config)
        ddim_scheduler(cfg)
        return NoiseSchedule(cfg)

    @staticmethod
    def from_scheduler(scheduler: Any) -> "NoiseSchedule":
        """From a diffusers scheduler object (its ``config``) or a plain config dict."""
        return NoiseSchedule.from_config(scheduler)

    @property
    def num_train_timesteps(self) -> int:
        return int(self.config.get("num_train_timesteps", 1000))

    def schedule(self, steps: int) -> "Schedule":
        """The K-step sub-schedule of ``DDIMScheduler.set_timesteps(steps)``."""
        n = self.num_train_timesteps
        if not 1 <= steps <= n:
            raise ValueError(f"steps must be in [1, {n}], got {steps}")
        scheduler = ddim_scheduler(self.config)
        scheduler.set_timesteps(int(steps))
        return Schedule(scheduler, 0)


@dataclass(frozen=True)
class Schedule:
    """Steps ``start`` … K−1 of a DDIMScheduler set to K inference steps (index i ↔ timestep t_{start+i}).

    ``step``/``mean``/``sigma``/``noisy`` are the scheduler's own ``step`` and ``add_noise``; ``alpha_bar``,
    ``alpha_bar_prev`` and ``sigmas`` are read back from it (float64 copies, for inspection)."""

    scheduler: Any
    start: int = 0

    def __post_init__(self) -> None:
        if len(self) == 0:
            raise ValueError("a schedule needs at least one step")

    def __len__(self) -> int:
        return len(self.scheduler.timesteps) - self.start

    @property
    def timesteps(self) -> tuple[int, ...]:
        return tuple(int(t) for t in self.scheduler.timesteps[self.start:])

    def _prev(self, t: int) -> int:
        # DDIMScheduler.step's own rule for the previous timestep.
        return t - self.scheduler.config.num_train_timesteps // self.scheduler.num_inference_steps

    @property
    def alpha_bar(self) -> np.ndarray:
        """ᾱ_{t_i} (float64 copy of the scheduler's float32 ``alphas_cumprod``)."""
        ac = self.scheduler.alphas_cumprod.double().cpu().numpy()
        return ac[list(self.timesteps)]

    @property
    def alpha_bar_prev(self) -> np.ndarray:
        """ᾱ of the step's target (``final_alpha_cumprod`` after the last)."""
        ac = self.scheduler.alphas_cumprod.double().cpu().numpy()
        final = float(self.scheduler.final_alpha_cumprod)
        return np.array([ac[p] if p >= 0 else final for p in map(self._prev, self.timesteps)])

    @property
    def sigmas(self) -> np.ndarray:
        """σ_{t_i} of every step, as the scheduler's ``step`` uses them."""
        return np.array([float(self.sigma(i)) for i in range(len(self))])

    def step(self, eps: torch.Tensor, i: int, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """x_{t_{i+1}} = μ_i(x, ε̂) + σ_i z: ``DDIMScheduler.step(eta=1, variance_noise=z)`` (float32)."""
        t = self.timesteps[i]
        return self.scheduler.step(eps.float(), t, x.float(), eta=1.0, variance_noise=z.float()).prev_sample

    def mean(self, eps: torch.Tensor, i: int, x: torch.Tensor) -> torch.Tensor:
        """μ_i(x, ε̂): the reverse step with a zero noise map."""
        return self.step(eps, i, x, torch.zeros_like(x, dtype=torch.float32))

    def sigma(self, i: int) -> torch.Tensor:
        """σ_i (a float32 0-d tensor), read from the scheduler's ``step`` itself: the step of x = 0, ε̂ = 0 with
        noise 1 is exactly σ_i, so z = (x' − μ)/σ_i inverts that step with the very same σ."""
        dev = self.scheduler.alphas_cumprod.device  # add_noise may have moved it to the latents' device
        zero = torch.zeros(1, dtype=torch.float32, device=dev)
        return self.step(zero, i, zero, torch.ones(1, dtype=torch.float32, device=dev))[0]

    def predicted_x0(self, eps: torch.Tensor, i: int, x: torch.Tensor) -> torch.Tensor:
        """x̂₀ = (x − √(1 − ᾱ_t) ε̂)/√ᾱ_t, the scheduler's ``pred_original_sample``."""
        t = self.timesteps[i]
        zero = torch.zeros_like(x, dtype=torch.float32)
        return self.scheduler.step(eps.float(), t, x.float(), eta=1.0, variance_noise=zero).pred_original_sample

    def noisy(self, x0: torch.Tensor, noise: torch.Tensor, i: int) -> torch.Tensor:
        """x̃_{t_i} = √ᾱ_{t_i} x₀ + √(1 − ᾱ_{t_i}) ε̃ (eq. 6), ``DDIMScheduler.add_noise``."""
        t = torch.tensor([self.timesteps[i]], dtype=torch.long)
        return self.scheduler.add_noise(x0.float(), noise.float(), t)

    def tail(self, skip: int) -> "Schedule":
        """The schedule without its first ``skip`` (noisiest) steps."""
        if not 0 <= skip < len(self):
            raise ValueError(f"skip must be in [0, {len(self) - 1}] for a {len(self)}-step schedule, got {skip}")
        return Schedule(self.scheduler, self.start + skip)


def noisy_latents(x0: torch.Tensor, schedule: Schedule, noise: torch.Tensor) -> list[torch.Tensor]:
    """x̃_{t_i} for every step (eq. 6), plus x₀ itself last. ``noise`` is (K, *x0.shape) standard normal,
    one independent draw per step."""
    if noise.shape != (len(schedule), *x0.shape):
        raise ValueError(f"noise must be {(len(schedule), *x0.shape)}, got {tuple(noise.shape)}")
    out = [schedule.noisy(x0, noise[i], i) for i in range(len(schedule))]
    out.append(x0.float())
    return out


def draw_noise(shape: tuple[int, ...], steps: int, seed: int) -> torch.Tensor:
    """(steps, *shape) float32 standard normal from a CPU generator seeded with ``seed`` (device independent)."""
    g = torch.Generator("cpu").manual_seed(int(seed))
    return torch.randn((steps, *shape), generator=g, dtype=torch.float32)


def noise_map(x_next: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, last: bool,
              zero_last_noise: bool) -> torch.Tensor:
    """Eq. 7: z_t = (x_{t−1} − μ_t)/σ_t; zero on the last step when ``zero_last_noise`` (the reference's)."""
    if last and zero_last_noise:
        return torch.zeros_like(mu)
    return (x_next - mu) / sigma.to(mu.device)


@dataclass(frozen=True)
class Inversion:
    """Result of :func:`invert`: the noise maps z_t (K, …), the trajectory x_{t_1} … x_{t_K}, x₀′ (K+1, …)
    as re-derived by the reverse step, and the input x₀."""

    schedule: Schedule
    zs: torch.Tensor
    trajectory: torch.Tensor
    x0: torch.Tensor


EpsFn = Callable[[torch.Tensor, int], torch.Tensor]
"""ε̂(x_t, i): the guided noise prediction at step i of the schedule, float32 out."""


def invert(eps_fn: EpsFn, x0: torch.Tensor, schedule: Schedule, noise: torch.Tensor,
           zero_last_noise: bool = False) -> Inversion:
    """Edit-friendly DDPM inversion of ``x0`` (any batch shape) with ``eps_fn`` (eq. 6–7)."""
    targets = noisy_latents(x0, schedule, noise)
    x = targets[0]
    traj, zs = [x], []
    n = len(schedule)
    for i in range(n):
        eps = eps_fn(x, i)
        z = noise_map(targets[i + 1], schedule.mean(eps, i, x), schedule.sigma(i), i == n - 1, zero_last_noise)
        x = schedule.step(eps, i, x, z)  # the sampler's own float value of x_{t_{i+1}}
        zs.append(z)
        traj.append(x)
    return Inversion(schedule, torch.stack(zs), torch.stack(traj), x0.float())


def sample(eps_fn: EpsFn, x_start: torch.Tensor, zs: torch.Tensor, schedule: Schedule,
           callback: Callable[[int, torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
    """DDPM sampling (η = 1) from ``x_start`` at t_1 with the given noise maps (``variance_noise``);
    ``callback(i, x)`` may replace x after each step (latent blending)."""
    if zs.shape[0] != len(schedule):
        raise ValueError(f"need one noise map per step: {len(schedule)} steps but {zs.shape[0]} maps")
    x = x_start.float()
    for i in range(len(schedule)):
        x = schedule.step(eps_fn(x, i), i, x, zs[i])
        if callback is not None:
            x = callback(i, x)
    return x
