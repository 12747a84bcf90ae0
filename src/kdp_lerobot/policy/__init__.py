"""The ``kdp`` LeRobot policy: Knowledge-Driven Diffusion Policy.

Importing this package registers ``KDPConfig`` as policy type ``"kdp"`` (what LeRobot's plugin
discovery needs). The model and processor modules are imported on first use, because they pull in
diffusers and the rest of ``lerobot.policies``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .configuration_kdp import PRESETS, KDPConfig

if TYPE_CHECKING:
    from .capture import RoutingRecorder
    from .modeling_kdp import KDPPolicy, parameter_counts
    from .processor_kdp import make_kdp_pre_post_processors

__all__ = [
    "PRESETS",
    "KDPConfig",
    "KDPPolicy",
    "RoutingRecorder",
    "make_kdp_pre_post_processors",
    "parameter_counts",
]

_LAZY = {
    "KDPPolicy": ".modeling_kdp",
    "parameter_counts": ".modeling_kdp",
    "RoutingRecorder": ".capture",
    "make_kdp_pre_post_processors": ".processor_kdp",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
