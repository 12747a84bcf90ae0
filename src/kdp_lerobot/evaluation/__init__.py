"""Closed-loop evaluation: the paper's six metrics."""

from kdp_lerobot.evaluation.metrics import EpisodeResult, markdown_table, run_episode, summarize

__all__ = ["EpisodeResult", "markdown_table", "run_episode", "summarize"]
