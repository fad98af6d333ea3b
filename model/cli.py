"""`movin train` (`movin dataset` is `evaluation.dataset`)."""

from model.train import cmd_train

__all__ = ["cmd_train"]
