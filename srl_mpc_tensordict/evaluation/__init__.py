"""Evaluation: the runner, metrics, tables and plots (SPEC §2, §8)."""

from .runner import COLUMNS, EvalResult, evaluate, run_episodes, summarize

__all__ = ["COLUMNS", "EvalResult", "evaluate", "run_episodes", "summarize"]
