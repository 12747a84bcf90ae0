"""``kdp-benchmark``: closed-loop metrics of any LeRobot policy checkpoint, or of the rule expert.

    kdp-benchmark --policy outputs/train/kdp/checkpoints/last/pretrained_model --episodes 50
    kdp-benchmark --policy expert --episodes 50
    kdp-benchmark --policy rpid --episodes 50
    kdp-benchmark --policy expert --scenarios Route --episodes 30   # continuous routes, per block type

Episodes run in waves of ``--batch-envs`` envs stepped in lockstep, so the policy sees one batched
observation per decision (a finished env keeps feeding its last observation until the wave ends;
its actions are discarded). Episode ``i`` of a scenario uses seed ``--seed + i`` for the env and,
for kdp policies, for its own sampler generator, so results do not depend on the batch size
(LeRobot's other policies share torch's generator within a wave: use ``--batch-envs 1`` for them
where that matters). Writes ``results.json`` and ``results.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE, EpisodeResult, markdown_table, summarize


def make_env(env_id: str, actor=None, **kwargs):
    """``gym.make(env_id, **kwargs)`` with the env options the actor's observations need
    (``actor.env_config``: the Doppler LiDAR for a policy trained on it) merged into ``config``."""
    import gymnasium as gym

    import kdp_lerobot  # noqa: F401  (registers the envs)

    config = {**getattr(actor, "env_config", {}), **kwargs.pop("config", {})}
    if config:
        kwargs["config"] = config
    return gym.make(env_id, **kwargs)


class ExpertActor:
    """The rule expert behind the same interface as a policy."""

    name = "expert"
    batched = False
    env_config: dict = {}  # reads the scene, so any env options do

    def __init__(self, style: str = "default"):
        from kdp_lerobot.expert import RuleExpert, expert_config

        self.expert = RuleExpert(expert_config(style))

    def reset(self, seeds: list[int] | None = None) -> None:
        """The expert is deterministic and keeps no state."""

    def act(self, envs, obs_list) -> np.ndarray:
        return np.stack([self.expert.act(env) for env in envs])


class RPIDActor:
    """The RPID rule baseline (``kdp_lerobot.baselines``): it drives from the observation alone."""

    name = "rpid"
    batched = False
    env_config: dict = {}  # the plain LiDAR

    def __init__(self):
        from kdp_lerobot.baselines import RPIDDriver

        self.driver = RPIDDriver()

    def reset(self, seeds: list[int] | None = None) -> None:
        self.driver.reset()

    def act(self, envs, obs_list) -> np.ndarray:
        return np.stack([self.driver.act(obs) for obs in obs_list])


class PolicyActor:
    """A LeRobot policy checkpoint with its saved pre/post-processors."""

    batched = True

    def __init__(self, path: str, device: str = "cpu", overrides: dict | None = None):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        import lerobot_policy_kdp  # noqa: F401  (registers the kdp config)

        self.torch = torch
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.device = device
        for key, value in (overrides or {}).items():
            if not hasattr(cfg, key):
                raise ValueError(f"policy type {cfg.type!r} has no config field {key!r}")
            setattr(cfg, key, value)
        if overrides and hasattr(cfg, "__post_init__"):
            cfg.__post_init__()  # re-validate after overrides
        self.name = cfg.type
        self.config = cfg
        self.policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=path)
        #: the env options whose observations the policy was trained on (:func:`make_env`)
        self.env_config = spec.env_options({k: tuple(f.shape) for k, f in cfg.input_features.items()})
        self.device = device
        self.generators = None  # per-episode sampler generators, set by reset(seeds)

    def reset(self, seeds: list[int] | None = None) -> None:
        """Clear the policy's queues and seed its sampler for a wave of episodes with these seeds.

        A policy whose ``select_action`` takes ``generator`` (kdp) gets one generator per episode,
        seeded with the episode's seed, so an episode's result depends only on its seed, not on
        ``--batch-envs`` or its place in the wave. Other LeRobot policies draw from torch's global
        generator, seeded once per wave with its first seed (batch-independent with one env per wave).
        """
        self.policy.reset()
        self.generators = None
        if seeds:
            self.torch.manual_seed(seeds[0])
            if self.per_episode_noise:
                self.generators = [self.torch.Generator().manual_seed(int(s)) for s in seeds]

    @property
    def per_episode_noise(self) -> bool:
        return "generator" in inspect.signature(self.policy.select_action).parameters

    def act(self, envs, obs_list) -> np.ndarray:
        torch = self.torch
        lidar = np.stack([o["environment_state"] for o in obs_list])
        if not self.env_config.get("lidar_doppler") and lidar.shape[1] == spec.env_state_dim(True):
            lidar = lidar[:, : spec.LIDAR_RAYS]  # a Doppler env: a policy of the plain LiDAR reads its ranges
        batch = {
            "observation.state": torch.from_numpy(np.stack([o["agent_pos"] for o in obs_list])),
            "observation.environment_state": torch.from_numpy(lidar),
        }
        # the task strings, as lerobot-eval passes them (the task routing design needs them); callers
        # that time the policy on stored observations pass no envs (None) and get no task
        tasks = [getattr(getattr(env, "unwrapped", None), "task_description", None) for env in envs]
        if all(isinstance(t, str) for t in tasks):
            batch["task"] = tasks
        kwargs = {}
        if self.generators is not None:
            if len(self.generators) != len(obs_list):
                raise ValueError(f"{len(obs_list)} observations for a wave reset with {len(self.generators)} seeds")
            kwargs["generator"] = self.generators
        with torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(batch), **kwargs))
        return action.cpu().numpy().reshape(len(obs_list), -1)


#: ``--temporal-ensemble-coeff off``: no temporal ensembling, whatever the checkpoint's config says.
ENSEMBLE_OFF = "off"
#: Policy types whose config has ``temporal_ensemble_coeff`` (LeRobot's ACT, and ours).
ENSEMBLING_TYPES = ("kdp", "act")


def ensemble_coeff_arg(text: str) -> float | str:
    """``--temporal-ensemble-coeff``: a float (ACT's weight exponent), or ``off``."""
    if text.strip().lower() in (ENSEMBLE_OFF, "none"):
        return ENSEMBLE_OFF
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'off', got {text!r}") from None


def brake_dim_arg(text: str) -> int | str:
    """``--ensemble-brake-dim``: an action index (1, the accelerator, for the driving env), or ``off``."""
    if text.strip().lower() in (ENSEMBLE_OFF, "none"):
        return ENSEMBLE_OFF
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an action index or 'off', got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an action index >= 0, got {value}")
    return value


def load_policy_actor(path: str, device: str = "cpu", noise_scheduler: str | None = None,
                      num_inference_steps: int | None = None, require_type: str | None = None,
                      sampler_noise: str | None = None, sampler_temperature: float | None = None,
                      temporal_ensemble_coeff: float | str | None = None,
                      ddim_eta: float | None = None,
                      temporal_ensemble_brake_dim: int | str | None = None) -> PolicyActor:
    """A checkpoint directory as an actor, with the sampler overrides the CLIs offer
    (``sampler_noise``, ``sampler_temperature``, ``ddim_eta``, ``temporal_ensemble_brake_dim``: kdp
    only, see ``KDPConfig``; ``temporal_ensemble_coeff``: kdp and act; :data:`ENSEMBLE_OFF` runs a
    checkpoint that sets it without ensembling, and without its brake dimension).

    Raises :class:`~kdp_lerobot.evaluation.checkpoint.CheckpointError` (a ``ValueError``) naming the
    problem when the folder is not a pretrained_model that fits the driving env.
    """
    from kdp_lerobot.evaluation.checkpoint import CheckpointError, check_pretrained_model

    config = check_pretrained_model(path, require_type)
    overrides = {}
    if noise_scheduler:
        if "noise_scheduler_type" not in config:
            raise ValueError(f"--noise-scheduler: a {config['type']!r} policy has no diffusion sampler")
        overrides["noise_scheduler_type"] = noise_scheduler
    if num_inference_steps:
        if "num_inference_steps" not in config:
            raise ValueError(f"--num-inference-steps: a {config['type']!r} policy has no diffusion sampler")
        overrides["num_inference_steps"] = num_inference_steps
    if temporal_ensemble_coeff is not None:
        if config["type"] not in ENSEMBLING_TYPES:  # by type: older kdp checkpoints lack the field
            raise ValueError(f"--temporal-ensemble-coeff: a {config['type']!r} policy has no temporal ensembling")
        overrides["temporal_ensemble_coeff"] = None if temporal_ensemble_coeff == ENSEMBLE_OFF else temporal_ensemble_coeff
        if temporal_ensemble_coeff == ENSEMBLE_OFF and "temporal_ensemble_brake_dim" in config:
            overrides["temporal_ensemble_brake_dim"] = None
    if temporal_ensemble_brake_dim is not None:
        if config["type"] != "kdp":
            raise ValueError(f"--ensemble-brake-dim: a {config['type']!r} policy has no temporal_ensemble_brake_dim "
                             "setting (kdp only)")
        overrides["temporal_ensemble_brake_dim"] = (None if temporal_ensemble_brake_dim == ENSEMBLE_OFF
                                                    else temporal_ensemble_brake_dim)
    for flag, key, value in (("--sampler-noise", "sampler_noise", sampler_noise),
                             ("--sampler-temperature", "sampler_temperature", sampler_temperature),
                             ("--ddim-eta", "ddim_eta", ddim_eta)):
        if value is not None:
            if config["type"] != "kdp":
                raise ValueError(f"{flag}: a {config['type']!r} policy has no {key} setting (kdp only)")
            overrides[key] = value
    from draccus.utils import ParsingError

    try:
        return PolicyActor(path, device, overrides)
    except ParsingError as exc:  # draccus wraps the config's own validation error
        cause = exc.__cause__ or exc
        raise CheckpointError(f"{Path(path) / 'config.json'} is not a valid {config['type']!r} config: {cause}") from None
    except RuntimeError as exc:  # load_state_dict: weights that do not match config.json
        if "size mismatch" in str(exc) or "Missing key" in str(exc) or "Unexpected key" in str(exc):
            first = str(exc).strip().splitlines()
            detail = next((ln.strip() for ln in first if "size mismatch" in ln or "key" in ln.lower()), first[0])
            raise CheckpointError(f"{path}: model.safetensors does not match config.json ({detail})") from None
        raise


# -- continuous routes (kdp_lerobot/Route-v0): accepted besides the scenarios, with per-block metrics
ROUTE = "Route"


def scenarios_arg(text: str) -> list[str]:
    """``spec.scenarios_arg``, plus ``Route`` (the continuous route; not part of ``all``)."""
    from kdp_lerobot.env.registration import route_env_id

    parts = [t for t in text.split(",") if t.strip()]
    rest = [t for t in parts if not route_env_id(t)]
    if not parts or rest:
        scenarios = spec.scenarios_arg(",".join(rest) if parts else text)
    else:
        scenarios = []
    return scenarios + ([ROUTE] if len(rest) < len(parts) else [])


def _env_id(scenario: str) -> str:
    return "kdp_lerobot/Route-v0" if scenario == ROUTE else spec.env_id(scenario)


def run_wave(envs, actor, seeds: list[int], latencies: list[float]) -> list[EpisodeResult]:
    """Roll out one episode per env (seeded), stepping all envs together."""
    actor.reset(seeds)
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    n = len(envs)
    done = [False] * n
    stats = [{"reward": 0.0, "steps": 0, "speeds": [], "accs": [], "info": None, "truncated": False} for _ in range(n)]
    while not all(done):
        t0 = time.perf_counter()
        actions = actor.act(envs, obs)
        latencies.append(time.perf_counter() - t0)
        for i, env in enumerate(envs):
            if done[i]:
                continue
            o, r, term, trunc, info = env.step(actions[i])
            st = stats[i]
            obs[i] = o
            st["reward"] += r
            st["steps"] += 1
            st["speeds"].append(info["speed"])
            st["accs"].append(info["acceleration"])
            if term or trunc:
                done[i] = True
                st["info"], st["truncated"] = info, bool(trunc and not term)
    out = []
    for env, s, st in zip(envs, seeds, stats):
        info = st["info"]
        out.append(EpisodeResult(
            scenario=env.unwrapped.scenario, seed=s, success=bool(info["is_success"]), crashed=bool(info["crashed"]),
            out_of_road=bool(info["out_of_road"]) and not info["crashed"], time_limit=st["truncated"],
            reward=float(st["reward"]), steps=st["steps"], mean_speed=float(np.mean(st["speeds"])),
            acc_variance=float(np.var(st["accs"])),
        ))
        if hasattr(env.unwrapped, "route_summary"):  # a route: how far it got, block by block
            out[-1].route = env.unwrapped.route_summary(st["truncated"])
    return out


def _torch_threads() -> int | None:
    torch = sys.modules.get("torch")
    return torch.get_num_threads() if torch is not None else None


def benchmark(actor, scenarios: list[str], episodes: int, seed: int = EVAL_SEED_BASE, batch_envs: int = 8,
              progress: bool = True, max_episode_steps: int | None = None) -> dict:
    from tqdm import tqdm

    if episodes < 1 or batch_envs < 1:
        raise ValueError(f"episodes and batch_envs must be >= 1, got {episodes} and {batch_envs}")
    # A wave never holds more envs than there are episodes: each env costs a road build and a reset.
    width = min(batch_envs, episodes) if actor.batched else 1
    results: list[EpisodeResult] = []
    latencies: dict[str, list[float]] = {}
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    t_start = time.perf_counter()
    with tqdm(total=episodes * len(scenarios), desc=f"benchmark {actor.name}", unit="ep", disable=not progress) as bar:
        for sc in scenarios:
            envs = [make_env(_env_id(sc), actor, **kwargs) for _ in range(width)]
            lat = latencies.setdefault(sc, [])
            for start in range(0, episodes, width):
                seeds = [seed + i for i in range(start, min(start + width, episodes))]
                wave = run_wave(envs[: len(seeds)], actor, seeds, lat)
                results.extend(wave)
                bar.update(len(wave))
                bar.set_postfix(scenario=sc, success=f"{np.mean([r.success for r in results if r.scenario == sc]):.2f}")
            for env in envs:
                env.close()
    summary = summarize(results)
    for sc, lat in latencies.items():
        summary[sc]["decision_latency_ms_median"] = float(np.median(lat) * 1000)
        summary[sc]["batch_envs"] = width
    routes = [r.route for r in results if hasattr(r, "route")]
    if routes:
        from kdp_lerobot.env.route import route_metrics

        summary[ROUTE]["route"] = route_metrics(routes)
    return {
        "policy": actor.name,
        "summary": summary,
        "episodes": [{**r.to_dict(), **({"route": r.route} if hasattr(r, "route") else {})} for r in results],
        "seeds": f"{seed}..{seed + episodes - 1} per scenario",
        "env_config": dict(getattr(actor, "env_config", {})),  # the options the envs were made with
        "wall_time_s": time.perf_counter() - t_start,
        "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
        "torch_threads": _torch_threads(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kdp-benchmark", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    p.add_argument("--policy", required=True, help="a pretrained_model directory, 'expert' or 'rpid'")
    p.add_argument("--label", default=None, help="name in the tables (default: the policy type)")
    p.add_argument("--scenarios", type=scenarios_arg, default="all",
                   help=spec.SCENARIOS_HELP + "; or Route, the continuous route of blocks (per-block metrics)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per scenario")
    p.add_argument("--seed", type=int, default=EVAL_SEED_BASE, help="episode i uses seed + i (held out from recording)")
    p.add_argument("--batch-envs", type=int, default=8, help="envs stepped together, one batched policy call")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=spec.threads_arg, default=None,
                   help="torch threads; on a shared CPU, 1 avoids oversubscription (default: torch's choice)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the scenarios' time limits")
    p.add_argument("--noise-scheduler", choices=["DDPM", "DDIM"], default=None, help="kdp/diffusion: sampler")
    p.add_argument("--num-inference-steps", type=int, default=None, help="kdp/diffusion: denoising steps")
    p.add_argument("--sampler-noise", choices=["fresh", "episode"], default=None,
                   help="kdp: fresh noise at every decision, or the episode's first draws replayed (default: the checkpoint's)")
    p.add_argument("--sampler-temperature", type=float, default=None,
                   help="kdp, DDIM: scale of the initial noise (0: one deterministic action per history; default: the checkpoint's)")
    p.add_argument("--ddim-eta", type=float, default=None,
                   help="kdp, DDIM: share of fresh noise per denoising step, 0 (deterministic) to 1 "
                        "(default: the checkpoint's; the shipped KDP-small: 0)")
    p.add_argument("--temporal-ensemble-coeff", type=ensemble_coeff_arg, default=None, metavar="COEFF|off",
                   help="kdp, act: execute the weighted mean of the running plans' actions for this step "
                        "(ACT's temporal ensembling); 'off': without it, also where the checkpoint sets it "
                        "(default: the checkpoint's; the shipped KDP-small: 0.01)")
    p.add_argument("--ensemble-brake-dim", type=brake_dim_arg, default=None, metavar="DIM|off",
                   help="kdp, with ensembling: this action dimension executes the newest plan's command "
                        "when it is lower than the ensemble's (1: the accelerator, so a brake is not "
                        "averaged away; default: the checkpoint's, the shipped KDP-small: off)")
    p.add_argument("--out", default=None, help="directory for results.json and results.md")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    try:
        scenarios = args.scenarios
        if args.policy == "expert":
            actor = ExpertActor()
        elif args.policy == "rpid":
            actor = RPIDActor()
        else:
            actor = load_policy_actor(args.policy, args.device, args.noise_scheduler, args.num_inference_steps,
                                      sampler_noise=args.sampler_noise,
                                      sampler_temperature=args.sampler_temperature,
                                      temporal_ensemble_coeff=args.temporal_ensemble_coeff,
                                      ddim_eta=args.ddim_eta,
                                      temporal_ensemble_brake_dim=args.ensemble_brake_dim)
        result = benchmark(actor, scenarios, args.episodes, args.seed, args.batch_envs, not args.no_progress,
                           args.max_episode_steps)
    except ValueError as err:
        print(f"kdp-benchmark: error: {err}", file=sys.stderr)
        return 2
    label = args.label or result["policy"]
    result["label"] = label
    table = markdown_table(result["summary"], label)
    lat = ", ".join(f"{sc} {m['decision_latency_ms_median']:.1f} ms" for sc, m in result["summary"].items())
    if "route" in result["summary"].get(ROUTE, {}):
        from kdp_lerobot.env.route import route_metrics_markdown

        table += "\n\n" + route_metrics_markdown(result["summary"][ROUTE]["route"], label)
    print(table)
    print(f"median time per decision call (batch of up to {result['summary'][scenarios[0]]['batch_envs']} envs): {lat}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(result, indent=1))
        (out / "results.md").write_text(table + "\n\n" + f"Decision call latency (median): {lat}\n")
        print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
