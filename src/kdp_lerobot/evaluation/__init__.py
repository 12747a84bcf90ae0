"""Closed-loop evaluation: the paper's six metrics."""

from kdp_lerobot.evaluation.metrics import EpisodeResult, markdown_table, summarize

__all__ = ["EpisodeResult", "markdown_table", "summarize"]
