"""Module LeRobot's plugin discovery imports (by the distribution's name): registers the `kdp`
policy config and the `kdp_driving` env config, so `lerobot-train`/`lerobot-eval` need no flag."""

import kdp_lerobot  # noqa: F401  (registers the gymnasium envs)
import kdp_lerobot.env.lerobot_config  # noqa: F401  (--env.type=kdp_driving)
import kdp_lerobot.policy.configuration_kdp  # noqa: F401  (--policy.type=kdp)
import kdp_lerobot.baselines.ibc.configuration_ibc  # noqa: F401  (--policy.type=ibc)
