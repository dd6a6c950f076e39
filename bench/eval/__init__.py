"""`corsair eval`: the paper's Tables I-III (Sec. V) and Fig. 5 on held-out shapes, every method
side by side on the same pairs. Metric definitions: docs/evaluation.md."""

from bench.eval.runner import run

__all__ = ["run"]
