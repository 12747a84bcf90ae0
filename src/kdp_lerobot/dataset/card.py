"""The dataset card (``README.md`` in the dataset root, Hugging Face hub style)."""

from __future__ import annotations

from pathlib import Path

from kdp_lerobot import spec
from kdp_lerobot.env.base import CRASH_PENALTY, OUT_OF_ROAD_PENALTY, PROGRESS_WEIGHT, SPEED_WEIGHT, SUCCESS_REWARD

REWARD_DOC = (
    f"Per step: {PROGRESS_WEIGHT:g} x progress along the route (m) + {SPEED_WEIGHT:g} x speed / 80 km/h. "
    f"The step that ends the episode gets instead {SUCCESS_REWARD:+g} on reaching the goal, "
    f"{CRASH_PENALTY:+g} on a crash, {OUT_OF_ROAD_PENALTY:+g} on leaving the road."
)


def dagger_text(dagger: dict | None, summary) -> str:
    """The card's paragraph on a DAgger round (empty for an expert recording)."""
    if not dagger:
        return ""
    frames = sum(summary.frames.values())
    return f"""
## DAgger round

Recorded with `kdp-record --policy`: the policy below drove, mixed with the rule expert per decision
(with probability beta the expert's action was executed, else the policy's; the coin and the
policy's sampler were seeded from the episode seed). `action` is always the expert's label for the
state, `executed_action` what the env executed, `expert_executed` which of the two it was. Failed
episodes are kept unless `--drop-failed`; the success rate in the table above is the mixed driver's.

| | |
|---|---|
| policy | `{dagger['policy']}` ({dagger.get('policy_type')}) |
| beta | {dagger['beta']:g} |
| sampler | {dagger['sampler']} |
| seeds | {dagger['seeds']} |
| frames executed by the expert | {summary.expert_frames} of {frames} |
"""


def card_text(repo_id: str, summary, seed: int, noise: float = 0.0, dagger: dict | None = None,
              expert_style: str = "default", lidar_doppler: bool = False) -> str:
    from kdp_lerobot.expert import EXPERT_STYLES

    changed = ", ".join(f"`{k}` {str(v).lower() if isinstance(v, bool) else format(v, 'g')}"
                        for k, v in EXPERT_STYLES[expert_style].items())
    style = f"`{expert_style}`" + (f" ({changed}; the other parameters as in `ExpertConfig`)" if changed else "")
    tasks = "\n".join(f"| {i} | {sc} | {spec.TASKS[sc]} |" for i, sc in enumerate(spec.SCENARIOS))
    return f"""---
license: apache-2.0
task_categories:
- robotics
tags:
- LeRobot
- autonomous-driving
- highway-env
- kdp
configs:
- config_name: default
  data_files: data/*/*.parquet
---

# {repo_id}

Expert demonstrations for the Knowledge-Driven Diffusion Policy (KDP), recorded with
`kdp-record` from the `lerobot_policy_kdp` package: a rule-based driver (IDM speed control,
pure-pursuit steering, gap acceptance at conflicts) in three highway-env scenarios. LeRobot
dataset format v3.0, 10 frames per second (one frame per decision).

## Episodes

Episode i of every scenario was recorded with env seed {seed} + i. Expert style: {style}.
LiDAR: {"with the env option `lidar_doppler` (each ray's range, then its radial speed: " + str(spec.env_state_dim(True)) + " values; `kdp-record --lidar-doppler`)" if lidar_doppler else "ranges only (" + str(spec.LIDAR_RAYS) + " values)"}.
Action noise (DART): {noise:g}
({"the env executed the expert's action plus correlated noise of this standard deviation, `executed_action`; `action` is the expert's command" if noise > 0 else "a DAgger round: `executed_action` is the expert's or the policy's action, see below" if dagger else "`action` is exactly what the env executed"}).

{summary.table()}
{dagger_text(dagger, summary)}
## Scenarios (`scenario_index`, `task`)

| scenario_index | scenario | task |
|---|---|---|
{tasks}

`task_index` follows the order in which tasks first appear in the dataset; `scenario_index` is the
fixed index above.

## Features

{spec.feature_table_markdown()}
### Other columns

| key | dtype | meaning |
|---|---|---|
| `executed_action` | float32 (2) | what the env executed: `action` plus the recording noise (equal to `action` without noise), or in a DAgger round the policy's action where `expert_executed` is false |
| `expert_executed` | bool | the executed action was the expert's (all true outside DAgger rounds) |
| `next.reward` | float32 | reward after the action: {REWARD_DOC} |
| `next.done` | bool | the episode ended after this action (success, crash, off road or time limit) |
| `next.success` | bool | the ego reached its route's goal after this action |
| `scenario_index` | int64 | index of the scenario, see above |

## Loading

```python
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("{repo_id}", root="<this folder>",
                    delta_timestamps={{"action": [i / 10 for i in range(-1, 7)]}})

import datasets
raw = datasets.load_dataset("parquet", data_dir="<this folder>/data", split="train")
```
"""


def write_card(root: str | Path, repo_id: str, summary, seed: int, noise: float = 0.0,
               dagger: dict | None = None, expert_style: str = "default", lidar_doppler: bool = False) -> Path:
    path = Path(root) / "README.md"
    path.write_text(card_text(repo_id, summary, seed, noise, dagger, expert_style, lidar_doppler))
    return path
