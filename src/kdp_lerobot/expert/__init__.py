"""The rule-based expert driver whose demonstrations train the policy."""

from kdp_lerobot.expert.rule_expert import ExpertConfig, RuleExpert

__all__ = ["ExpertConfig", "RuleExpert"]
