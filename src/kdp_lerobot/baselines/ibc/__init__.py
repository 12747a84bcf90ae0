"""IBC (implicit behaviour cloning), the implicit-imitation baseline, as the LeRobot policy type ``ibc``.

Registered by ``lerobot_policy_kdp`` (importing :mod:`.configuration_ibc`); the factory finds
:class:`~.modeling_ibc.IBCPolicy` and :func:`~.processor_ibc.make_ibc_pre_post_processors` by name.
"""

from kdp_lerobot.baselines.ibc.configuration_ibc import IBCConfig

__all__ = ["IBCConfig"]
