"""The rule-based expert driver whose demonstrations train the policy."""

from kdp_lerobot.expert.rule_expert import EXPERT_STYLES, ExpertConfig, RuleExpert, expert_config

__all__ = ["EXPERT_STYLES", "ExpertConfig", "RuleExpert", "expert_config"]
