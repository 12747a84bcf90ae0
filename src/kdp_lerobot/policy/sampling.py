"""Reverse-diffusion loop with per-step coefficients taken from a diffusers scheduler.

``scheduler.step`` recomputes its coefficients from tensors, looks the previous timestep up with
``nonzero`` and builds an output dataclass at every call; over 100 steps that Python and small-op
overhead is comparable to a whole denoiser call of KDP-small. Here the coefficients of every step are
read from the scheduler once (:func:`schedule_coefficients`), and each step is six in-place ops
(:func:`sample_loop`). The update is the one diffusers implements (tests check equality, including
the random draws, which come from the same generator in the same order):

* DDPM: x0 = (x - sqrt(1 - abar_t) eps) / sqrt(abar_t), clipped; x_prev = c0 x0 + c1 x + sigma_t z,
  with diffusers' ``fixed_small`` variance and z drawn only for t > 0.
* DDIM: x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev - s_t^2) eps + s_t z, with
  s_t = eta sqrt((1 - abar_prev) / (1 - abar_t) (1 - abar_t / abar_prev)); eta = 0 (LeRobot's DDIM)
  draws nothing, eta > 0 draws z at every step, as diffusers does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from diffusers.utils.torch_utils import randn_tensor
from torch import Tensor


@dataclass(frozen=True)
class StepCoefficients:
    """Per-step scalars of one schedule, in the order the steps run."""

    timesteps: tuple[int, ...]
    sqrt_one_minus_abar: tuple[float, ...]  # sqrt(1 - abar_t)
    sqrt_abar: tuple[float, ...]  # sqrt(abar_t)
    c_x0: tuple[float, ...]  # weight of the predicted clean sample
    c_x: tuple[float, ...]  # weight of the current sample (DDPM)
    c_eps: tuple[float, ...]  # weight of the predicted noise (DDIM)
    sigma: tuple[float, ...]  # std of the added noise
    draws_noise: tuple[bool, ...]  # whether diffusers draws a noise sample at this step
    prediction_type: str
    clip_range: float | None  # None: no clipping

    @property
    def num_steps(self) -> int:
        return len(self.timesteps)


def schedule_coefficients(
    scheduler: DDPMScheduler | DDIMScheduler, num_inference_steps: int, eta: float = 0.0
) -> StepCoefficients:
    """Read the per-step update coefficients from a diffusers scheduler (calls ``set_timesteps``);
    ``eta``: DDIM's noise share (``DDIMScheduler.step``'s argument)."""
    if eta and not isinstance(scheduler, DDIMScheduler):
        raise ValueError(f"eta={eta} is a DDIM setting; got {type(scheduler).__name__}")
    scheduler.set_timesteps(num_inference_steps)
    cfg = scheduler.config
    acp = scheduler.alphas_cumprod  # float32, as diffusers computes with it
    one = torch.tensor(1.0)
    rows: dict[str, list] = {k: [] for k in ("t", "so", "sa", "cx0", "cx", "ceps", "sig", "draw")}
    for t_tensor in scheduler.timesteps:
        t = int(t_tensor)
        a_t = acp[t]
        if isinstance(scheduler, DDIMScheduler):
            prev = t - cfg.num_train_timesteps // scheduler.num_inference_steps
            a_prev = acp[prev] if prev >= 0 else scheduler.final_alpha_cumprod
            # diffusers' _get_variance, scaled by eta; with eta > 0 it draws at every step, the last
            # one included (where the variance is 0), so the generators advance alike.
            sig = eta * ((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)) ** 0.5
            cx0, cx, ceps = a_prev**0.5, 0.0, (1 - a_prev - sig**2) ** 0.5
            draw = eta > 0
        elif isinstance(scheduler, DDPMScheduler):
            if cfg.variance_type != "fixed_small":
                raise ValueError(f"Only variance_type='fixed_small' is supported. Got {cfg.variance_type!r}.")
            prev = int(scheduler.previous_timestep(t))
            a_prev = acp[prev] if prev >= 0 else one
            beta_prod_t, beta_prod_prev = 1 - a_t, 1 - a_prev
            cur_alpha = a_t / a_prev
            cur_beta = 1 - cur_alpha
            cx0 = a_prev**0.5 * cur_beta / beta_prod_t
            cx = cur_alpha**0.5 * beta_prod_prev / beta_prod_t
            ceps = 0.0
            variance = torch.clamp(beta_prod_prev / beta_prod_t * cur_beta, min=1e-20)
            draw = t > 0
            sig = variance**0.5 if draw else 0.0
        else:
            raise TypeError(f"Unsupported scheduler {type(scheduler).__name__}.")
        rows["t"].append(t)
        rows["draw"].append(bool(draw))
        for key, value in zip(
            ("so", "sa", "cx0", "cx", "ceps", "sig"),
            ((1 - a_t) ** 0.5, a_t**0.5, cx0, cx, ceps, sig),
            strict=True,
        ):
            rows[key].append(float(value))
    return StepCoefficients(
        timesteps=tuple(rows["t"]),
        sqrt_one_minus_abar=tuple(rows["so"]),
        sqrt_abar=tuple(rows["sa"]),
        c_x0=tuple(rows["cx0"]),
        c_x=tuple(rows["cx"]),
        c_eps=tuple(rows["ceps"]),
        sigma=tuple(rows["sig"]),
        draws_noise=tuple(rows["draw"]),
        prediction_type=cfg.prediction_type,
        clip_range=cfg.clip_sample_range if cfg.clip_sample else None,
    )


#: A generator for the whole batch, or one per sample (diffusers' convention): with one per sample,
#: a sample's draws depend only on its own generator, not on the batch it shares a call with.
Generators = torch.Generator | Sequence[torch.Generator] | None


def per_sample_generators(generator: Generators, batch: int) -> list[torch.Generator] | None:
    """The list of per-sample generators (checked to be one per row), or None for a single one."""
    if generator is None or isinstance(generator, torch.Generator):
        return None
    gens = list(generator)
    if len(gens) != batch:
        raise ValueError(f"{len(gens)} generators for a batch of {batch}: give one per sample")
    return gens


def randn(shape: tuple[int, ...], generator: Generators, device=None, dtype=torch.float32) -> Tensor:
    """Standard normal draws of ``shape``; with a list of generators, row b from ``generator[b]``
    (diffusers' ``randn_tensor``, so the reference path draws the same numbers)."""
    gens = per_sample_generators(generator, shape[0])
    return randn_tensor(tuple(shape), generator=gens if gens is not None else generator,
                        device=torch.device(device or "cpu"), dtype=dtype)


def rand(shape: tuple[int, ...], generator: Generators, device=None, dtype=torch.float32) -> Tensor:
    """Uniform draws in [0, 1) of ``shape``, seeded as :func:`randn` (row b from ``generator[b]``)."""
    gens = per_sample_generators(generator, shape[0])
    if gens is None:
        gen_device = generator.device if generator is not None else device
        u = torch.rand(shape, generator=generator, device=gen_device, dtype=dtype)
    else:
        u = torch.stack([torch.rand(shape[1:], generator=g, device=g.device, dtype=dtype) for g in gens])
    return u.to(device) if device is not None else u


def scheduler_step(coef: StepCoefficients, i: int, model_output: Tensor, sample: Tensor,
                   generator: Generators = None) -> Tensor:
    """The i-th update x_t -> x_prev (same result as diffusers' ``step``, fewer ops)."""
    if coef.prediction_type == "epsilon":
        eps = model_output
        x0 = torch.add(sample, eps, alpha=-coef.sqrt_one_minus_abar[i]).div_(coef.sqrt_abar[i])
    else:  # "sample": the model predicts x0; DDIM needs the implied noise.
        x0 = model_output.clone()
        eps = (sample - coef.sqrt_abar[i] * x0) / coef.sqrt_one_minus_abar[i] if coef.c_eps[i] else None
    if coef.clip_range is not None:
        x0.clamp_(-coef.clip_range, coef.clip_range)
    out = x0.mul_(coef.c_x0[i])
    if coef.c_x[i]:
        out.add_(sample, alpha=coef.c_x[i])
    if coef.c_eps[i]:
        out.add_(eps, alpha=coef.c_eps[i])
    if coef.draws_noise[i]:
        z = randn(tuple(sample.shape), generator, sample.device, sample.dtype)
        out.add_(z, alpha=coef.sigma[i])
    return out


def sample_loop(
    denoise: Callable[[Tensor, int], Tensor],
    coef: StepCoefficients,
    noise: Tensor,
    generator: Generators = None,
) -> Tensor:
    """Run the reverse process from ``noise``; ``denoise(sample, i)`` predicts at the i-th timestep."""
    sample = noise
    for i in range(coef.num_steps):
        sample = scheduler_step(coef, i, denoise(sample, i), sample, generator)
    return sample


def _copy_generator(g: torch.Generator) -> torch.Generator:
    copy = torch.Generator(device=g.device)
    copy.set_state(g.get_state())
    return copy


class EpisodeNoise:
    """The sampler's draws of an episode's first decision, replayed at every later decision.

    With it (``KDPConfig.sampler_noise="episode"``) a DDIM policy is a fixed function of its
    observation history for the whole episode: the same scene gives the same plan, so the policy
    cannot switch between the modes of its action distribution (go or wait at a yield point) from
    one step to the next only because the noise changed. The first decision takes its generators
    from the caller (copied, so the caller's are not advanced), or seeds one from torch's global
    generator; :meth:`clear` (the policy's ``reset``) lets the next episode draw again.
    """

    def __init__(self) -> None:
        self._generators: Generators = None
        self._states: list[Tensor] = []

    def clear(self) -> None:
        self._generators, self._states = None, []

    def generators(self, generator: Generators, device: torch.device | str = "cpu") -> Generators:
        """Generators positioned at the episode's first draws (``generator`` is used only for the
        first decision after :meth:`clear`)."""
        if self._generators is None:
            if generator is None:
                seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
                self._generators = torch.Generator(device=torch.device(device)).manual_seed(seed)
            elif isinstance(generator, torch.Generator):
                self._generators = _copy_generator(generator)
            else:
                self._generators = [_copy_generator(g) for g in generator]
            self._states = [g.get_state() for g in self._listed()]
        else:
            for g, state in zip(self._listed(), self._states):
                g.set_state(state)
        return self._generators

    def _listed(self) -> list[torch.Generator]:
        gens = self._generators
        return [gens] if isinstance(gens, torch.Generator) else list(gens)
