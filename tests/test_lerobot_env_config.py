"""The `kdp_driving` env config that lerobot-eval uses."""

from __future__ import annotations

import numpy as np
import pytest


def test_plugin_module_registers_env_config():
    import lerobot_policy_kdp  # noqa: F401
    from lerobot.envs.configs import EnvConfig

    cfg = EnvConfig.get_choice_class("kdp_driving")(task="Intersection-v0")
    assert cfg.gym_id == "kdp_lerobot/Intersection-v0"
    vec = cfg.create_envs(n_envs=2)["kdp_driving"][0]
    obs, _ = vec.reset(seed=0)
    assert obs["agent_pos"].shape == (2, 24) and obs["environment_state"].shape == (2, 240)
    # lerobot maps the Dict observation to policy features
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation(obs)
    assert batch["observation.state"].shape == (2, 24)
    assert batch["observation.environment_state"].shape == (2, 240)
    vec.step(np.zeros((2, 2), dtype=np.float32))
    vec.close()


def test_unknown_task_is_rejected():
    import lerobot_policy_kdp  # noqa: F401
    from lerobot.envs.configs import EnvConfig

    with pytest.raises(ValueError, match="env.task"):
        EnvConfig.get_choice_class("kdp_driving")(task="Highway-v0")
