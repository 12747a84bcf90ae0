"""The paper's six closed-loop metrics, from per-episode results.

- success rate: episodes that reached the route's goal;
- collision rate: episodes that ended in a crash with a vehicle;
- average episodic reward: the env's return (see docs/environment.md);
- average velocity: the ego's mean speed over an episode's steps (m/s), averaged over episodes;
- acceleration variance: the variance of the ego's longitudinal acceleration (m/s^2) over an
  episode's steps, averaged over episodes;
- average completion steps: decisions to reach the goal, over successful episodes only.

Success and collision rates come with their 95 % Wilson score interval (``*_ci95``), which stays
inside [0, 1] and is honest at rates of 0 or 1, where the normal approximation claims certainty.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: Seeds for evaluation (test episodes) start here; recording uses 0, 1, 2, ... and tests use small seeds.
EVAL_SEED_BASE = 100_000
#: Validation seeds (choosing a checkpoint, ``kdp-select``) start here, apart from the test seeds below.
VAL_SEED_BASE = 150_000


def read_results(place: str) -> dict:
    """A ``kdp-benchmark --out`` folder's ``results.json``, or such a file itself (the copies in
    docs/results); FileNotFoundError naming the path (and the command that writes a folder's)."""
    path = Path(place) if place.endswith(".json") else Path(place) / "results.json"
    if not path.is_file():
        hint = "" if place.endswith(".json") else f" (run kdp-benchmark --out {place} first)"
        raise FileNotFoundError(f"{path} does not exist{hint}")
    return json.loads(path.read_text())


def paired_successes(a: list[dict], b: list[dict], *, subset: bool = False) -> dict[tuple[str, int], tuple[bool, bool]]:
    """Success of each episode of ``a`` beside the same episode of ``b``: {(scenario, seed): (a's, b's)}.

    ``a`` and ``b`` are the ``episodes`` lists of two benchmark results. The episodes must match:
    ValueError names those of ``a`` that ``b`` lacks and, unless ``subset`` (``b`` may hold more),
    those of ``b`` that ``a`` lacks.
    """
    success_b = {(e["scenario"], e["seed"]): e["success"] for e in b}
    pairs = {(e["scenario"], e["seed"]): (e["success"], success_b.get((e["scenario"], e["seed"]))) for e in a}
    missing = sorted(k for k, (_, sb) in pairs.items() if sb is None)
    extra = [] if subset else sorted(set(success_b) - set(pairs))
    if missing or extra:
        parts = [f"{label} {keys[:3]}{'...' if len(keys) > 3 else ''}"
                 for label, keys in (("the second lacks episodes", missing), ("the first lacks episodes", extra))
                 if keys]
        raise ValueError("; ".join(parts))
    return pairs


@dataclass
class EpisodeResult:
    scenario: str
    seed: int
    success: bool
    crashed: bool
    out_of_road: bool
    time_limit: bool
    reward: float
    steps: int
    mean_speed: float
    acc_variance: float

    def to_dict(self) -> dict:
        return asdict(self)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial rate (``z`` = the normal quantile)."""
    if n <= 0:
        raise ValueError(f"an interval needs at least one episode, got n={n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def summarize(results: list[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Per scenario (in first-seen order): the six metrics plus off-road and time-limit rates."""
    out: dict[str, dict[str, float]] = {}
    for sc in dict.fromkeys(r.scenario for r in results):
        rs = [r for r in results if r.scenario == sc]
        ok = [r for r in rs if r.success]
        out[sc] = {
            "episodes": len(rs),
            "success_rate": float(np.mean([r.success for r in rs])),
            "success_ci95": wilson_interval(len(ok), len(rs)),
            "collision_rate": float(np.mean([r.crashed for r in rs])),
            "collision_ci95": wilson_interval(sum(r.crashed for r in rs), len(rs)),
            "out_of_road_rate": float(np.mean([r.out_of_road for r in rs])),
            "time_limit_rate": float(np.mean([r.time_limit for r in rs])),
            "avg_episodic_reward": float(np.mean([r.reward for r in rs])),
            "avg_velocity": float(np.mean([r.mean_speed for r in rs])),
            "acceleration_variance": float(np.mean([r.acc_variance for r in rs])),
            # None (JSON null) when nothing succeeded: strict JSON has no NaN
            "avg_completion_steps": float(np.mean([r.steps for r in ok])) if ok else None,
        }
    return out


def _rate(m: dict, key: str) -> str:
    """``0.867 [0.70, 0.95]``: the rate and its 95 % interval (recomputed for results saved before
    the interval was stored)."""
    n = m["episodes"]
    lo, hi = wilson_interval(round(m[f"{key}_rate"] * n), n)
    return f"{m[f'{key}_rate']:.3f} [{lo:.2f}, {hi:.2f}]"


def markdown_table(summary: dict[str, dict[str, float]], label: str | None = None) -> str:
    head = "| " + ("model | " if label else "") + "scenario | episodes | success [95 % CI] | collision [95 % CI] | " \
           "off road | time limit | avg episodic reward | avg velocity (m/s) | acc. variance | " \
           "avg completion steps (successes) |"
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for sc, m in summary.items():
        rows.append(
            "| " + (f"{label} | " if label else "") + f"{sc} | {m['episodes']} | {_rate(m, 'success')} | "
            f"{_rate(m, 'collision')} | {m['out_of_road_rate']:.3f} | {m['time_limit_rate']:.3f} | "
            f"{m['avg_episodic_reward']:.2f} | {m['avg_velocity']:.2f} | {m['acceleration_variance']:.2f} | "
            + (f"{m['avg_completion_steps']:.1f} |" if m["avg_completion_steps"] is not None else "n/a |")
        )
    return "\n".join(rows)
