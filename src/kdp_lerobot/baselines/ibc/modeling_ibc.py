"""Implicit Behaviour Cloning (IBC) as a LeRobot policy: the implicit-imitation baseline.

An energy model ``E(o, a)`` (:class:`EnergyModel`) is trained with InfoNCE against counter-examples
drawn uniformly from the normalized action box (:meth:`IBCModel.compute_loss`); at inference a
derivative-free optimizer resamples and perturbs candidate actions with shrinking noise and returns
the one of lowest energy (:meth:`IBCModel.optimize`). Written for this project after Florence et
al. 2021; docs/baselines.md ("IBC") gives the algorithm and the results.

Randomness at inference: :meth:`IBCPolicy.select_action` takes ``generator``, one
``torch.Generator`` for the batch or one per sample, as KDP's does; ``kdp-benchmark`` then gives
each episode its own generator seeded with the episode's seed, so an episode's actions do not
depend on the batch it runs in. Without one, torch's global generator is used.
"""

# No `from __future__ import annotations`: LeRobot reads `IBCPolicy.__init__`'s `config` annotation
# at runtime (issubclass check in its generic policy tests), so it must be the class, not a string.
from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from ...policy.sampling import Generators, per_sample_generators, rand, randn
from .configuration_ibc import IBCConfig

_ACTIVATION = {"relu": nn.ReLU, "silu": nn.SiLU, "gelu": nn.GELU}


def multinomial(probs: Tensor, n: int, generator: Generators) -> Tensor:
    """``n`` indices per row of ``probs`` [B, M], drawn with replacement."""
    gens = per_sample_generators(generator, probs.shape[0])
    if gens is None:
        if generator is not None and generator.device != probs.device:
            return torch.multinomial(probs.to(generator.device), n, True, generator=generator).to(probs.device)
        return torch.multinomial(probs, n, True, generator=generator)
    rows = [torch.multinomial(p.to(g.device), n, True, generator=g) for p, g in zip(probs, gens)]
    return torch.stack(rows).to(probs.device)


# -------------------------------------------------------------------------------------------------
class EnergyModel(nn.Module):
    """``E(o, a) = head([f(o), a])``: an MLP on the observation encoding and the action chunk.

    The head's first linear layer on ``[f(o), a]`` is split into its observation part (evaluated
    once per sample, :meth:`encode`) and its action part (once per candidate, :meth:`energy`); the
    sum is the same linear layer on the concatenation.
    """

    def __init__(self, config: IBCConfig, obs_dim: int, action_dim: int):
        super().__init__()
        act = _ACTIVATION[config.activation]
        layers: list[nn.Module] = []
        d_in = obs_dim * config.n_obs_steps
        for _ in range(config.encoder_layers):
            layers += [nn.Linear(d_in, config.encoder_dim), act(), nn.Dropout(config.dropout)]
            d_in = config.encoder_dim
        self.encoder = nn.Sequential(*layers)
        width = config.head_dim
        self.obs_in = nn.Linear(config.encoder_dim, width, bias=False)
        self.action_in = nn.Linear(action_dim, width)
        head: list[nn.Module] = [act(), nn.Dropout(config.dropout)]
        for _ in range(config.head_layers - 1):
            head += [nn.Linear(width, width), act(), nn.Dropout(config.dropout)]
        head.append(nn.Linear(width, 1))
        self.head = nn.Sequential(*head)

    def encode(self, obs: Tensor) -> Tensor:
        """[B, n_obs, obs_dim] normalized observations -> [B, head_dim] (first head layer's obs part)."""
        return self.obs_in(self.encoder(obs.flatten(1)))

    def energy(self, z: Tensor, actions: Tensor) -> Tensor:
        """Energies [B, M] of candidate actions [B, M, action_dim] under encodings ``z`` [B, head_dim]."""
        return self.head(self.action_in(actions) + z[:, None, :]).squeeze(-1)


class IBCModel(nn.Module):
    """Energy model + InfoNCE loss + derivative-free optimizer."""

    def __init__(self, config: IBCConfig):
        super().__init__()
        self.config = config
        self.obs_keys = list(config.observation_features)
        self.action_dim = config.action_feature.shape[0]
        self.chunk_dim = config.horizon * self.action_dim
        self.net = EnergyModel(config, config.observation_dim, self.chunk_dim)

    def build_obs(self, batch: dict[str, Tensor]) -> Tensor:
        """[B, n_obs_steps, obs_dim]: the observation features concatenated at each step."""
        obs = torch.cat([batch[k] for k in self.obs_keys], dim=-1)
        if obs.ndim == 2:
            obs = obs.unsqueeze(1)
        if obs.shape[1] != self.config.n_obs_steps:
            raise ValueError(f"observations with {obs.shape[1]} steps; this policy needs {self.config.n_obs_steps}")
        return obs

    def compute_loss(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """InfoNCE: cross-entropy of the expert action (candidate 0) among it and
        ``num_counter_examples`` uniform counter-examples, logits ``-E / temperature``."""
        cfg = self.config
        obs = self.build_obs(batch)
        target = batch[ACTION]
        if target.ndim == 2:
            target = target.unsqueeze(1)
        target = target[:, : cfg.horizon].flatten(1)
        b = target.shape[0]
        bound = cfg.action_bound
        negatives = rand((b, cfg.num_counter_examples, self.chunk_dim), None, target.device, target.dtype)
        negatives = negatives * (2 * bound) - bound
        candidates = torch.cat([target[:, None, :], negatives], dim=1)
        energy = self.net.energy(self.net.encode(obs), candidates)
        logits = -energy / cfg.temperature
        labels = torch.zeros(b, dtype=torch.long, device=logits.device)
        per_sample = F.cross_entropy(logits, labels, reduction="none")
        with torch.no_grad():
            metrics = {
                "infonce_loss": per_sample.mean().item(),
                # The expert action has the lowest energy among all candidates.
                "expert_rank0": (logits.argmax(dim=1) == 0).float().mean().item(),
                "energy_gap": (energy[:, 1:].mean(dim=1) - energy[:, 0]).mean().item(),
            }
        return (per_sample if reduction == "none" else per_sample.mean()), metrics

    @torch.no_grad()
    def optimize(self, obs: Tensor, generator: Generators = None) -> Tensor:
        """Derivative-free optimization: the lowest-energy action chunk [B, horizon, A] (normalized)."""
        cfg = self.config
        b = obs.shape[0]
        z = self.net.encode(obs)
        m, bound = cfg.inference_samples, cfg.action_bound
        cand = rand((b, m, self.chunk_dim), generator, obs.device, obs.dtype) * (2 * bound) - bound
        sigma = cfg.inference_noise_init
        for _ in range(cfg.inference_iterations):
            probs = torch.softmax(-self.net.energy(z, cand) / cfg.inference_temperature, dim=1)
            idx = multinomial(probs, m, generator)
            cand = torch.gather(cand, 1, idx[:, :, None].expand(-1, -1, self.chunk_dim))
            cand = (cand + sigma * randn(tuple(cand.shape), generator, obs.device, obs.dtype)).clamp_(-bound, bound)
            sigma *= cfg.inference_noise_shrink
        best = self.net.energy(z, cand).argmin(dim=1)
        return cand[torch.arange(b, device=obs.device), best].view(b, cfg.horizon, self.action_dim)


class IBCPolicy(PreTrainedPolicy):
    """Implicit behaviour cloning: an energy model over actions, optimized without gradients."""

    config_class = IBCConfig
    name = "ibc"

    def __init__(self, config: IBCConfig, **kwargs):
        """``dataset_stats``/``dataset_meta`` may be passed by LeRobot's factory; normalization lives
        in the processors (:mod:`.processor_ibc`), so they are not needed here."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = IBCModel(config)
        self._queues: dict[str, deque] = {}
        self.reset()

    def get_optim_params(self) -> list[dict]:
        return [{"params": list(self.model.parameters())}]

    def reset(self) -> None:
        """Clear the observation and action queues; call on ``env.reset()``."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self.model.obs_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """InfoNCE loss and loggable scalars (infonce_loss, expert_rank0, energy_gap)."""
        return self.model.compute_loss(batch, reduction=reduction)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], generator: Generators = None, **kwargs) -> Tensor:
        """Actions [B, n_action_steps, A] (normalized). Uses the observation queues when
        ``select_action`` filled them, else the batch itself ([B, n_obs, dim] or [B, dim])."""
        if any(len(self._queues[k]) > 0 for k in self.model.obs_keys):
            obs_batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in self.model.obs_keys}
        else:
            obs_batch = {}
            for k in self.model.obs_keys:
                v = batch[k]
                obs_batch[k] = v.unsqueeze(1).expand(-1, self.config.n_obs_steps, -1) if v.ndim == 2 else v
        chunk = self.model.optimize(self.model.build_obs(obs_batch), generator=generator)
        return chunk[:, : self.config.n_action_steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], generator: Generators = None, **kwargs) -> Tensor:
        """One action [B, A] per observation of the batch; optimizes again every ``n_action_steps``
        calls. The first observation of an episode fills the whole history (``populate_queues``).
        ``generator``: the optimizer's randomness, one for the batch or one per sample."""
        batch = {k: batch[k] for k in self.model.obs_keys}
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(batch, generator=generator)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()


def parameter_count(config: IBCConfig) -> int:
    """Parameters of the energy model (built on the meta device: no memory, no time)."""
    with torch.device("meta"):
        net = EnergyModel(config, config.observation_dim, config.horizon * config.action_feature.shape[0])
    return sum(p.numel() for p in net.parameters())
