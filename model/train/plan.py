"""How long a run trains, and its learning rate and validations along the way: a number of
steps (`Steps`, the default) or a wall-clock budget for the whole command (`Budget`)."""

from __future__ import annotations

import time

from tqdm import tqdm

from model.train.config import TrainConfig

# What the end of a budgeted run needs beside its final validation: a checkpoint (about 1 s)
# and the ONNX export (about 4 s, and 5 s to import torch.onnx, on 2 loaded cores), with room.
EXPORT_S = 20.0
VALIDATION_SLACK = 1.5  # the final validation may take this much longer than the last one did


class Steps:
    """config.steps steps; the learning rate times lr_gamma_per_1000 every 1,000 steps; a
    validation every val.every steps and at the last."""

    def __init__(self, config: TrainConfig):
        self.config = config

    def begin(self, start: int, progress: bool = True) -> tqdm:
        """The progress bar of a run that starts training at step `start`."""
        return tqdm(total=self.config.steps, initial=start, mininterval=5, disable=not progress)

    def lr_factor(self, step: int) -> float:
        """The learning rate of `step` over optim.lr."""
        return self.config.optim.lr_gamma_per_1000 ** (step / 1000)

    def validate(self, done: int) -> bool:
        return done % self.config.val.every == 0

    def validated(self, seconds: float) -> None:
        """A validation took `seconds` (Steps does not need to know)."""

    def last(self, done: int) -> bool:
        return done >= self.config.steps

    def show(self, bar: tqdm, done: int, loss: float) -> None:
        bar.update(done - bar.n)
        bar.set_postfix(loss=f"{loss:.3f}", refresh=False)


class Budget:
    """A wall-clock budget of `seconds` for a whole command, counted from `start`.

    Training stops when what is left is what the end needs: the final validation (as long as
    the longest one so far, with slack), a checkpoint and the export (EXPORT_S). The learning
    rate decays exponentially with the share of the training time spent, from lr to
    lr * final_lr_ratio: the shipped run's schedule (lr 1e-3 to 3.5e-4 over its 10,500 steps)
    compressed into the budget. `validations` evenly spaced validations watch the run in
    between; max_steps, when given, stops it earlier.
    """

    def __init__(
        self,
        seconds: float,
        *,
        start: float | None = None,
        validations: int = 3,
        final_lr_ratio: float = 0.35,
        max_steps: int | None = None,
    ):
        if seconds <= 0:
            raise ValueError(f"a budget needs some time; got {seconds} s")
        self.seconds, self.start = float(seconds), time.monotonic() if start is None else start
        self.validations, self.final_lr_ratio = validations, final_lr_ratio
        self.max_steps = max_steps
        self.train_start = self.train_end = self.start
        self.validation_s, self.next_validation = 0.0, 1
        self.validated(0.0)

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def left(self) -> float:
        return self.seconds - self.elapsed()

    def begin(self, start: int, progress: bool = True) -> tqdm:
        """Training starts now (after the step-0 validation, which `validated` was told of)."""
        self.train_start = time.monotonic()
        fmt = "{percentage:3.0f}%|{bar}| {desc}"
        return tqdm(total=round(self.seconds), bar_format=fmt, disable=not progress)

    def validated(self, seconds: float) -> None:
        self.validation_s = max(self.validation_s, seconds)
        tail = VALIDATION_SLACK * self.validation_s + EXPORT_S
        self.train_end = self.start + self.seconds - tail

    def fraction(self) -> float:
        """The share of the training time spent, 0..1."""
        span = self.train_end - self.train_start
        return 1.0 if span <= 0 else min(1.0, (time.monotonic() - self.train_start) / span)

    def lr_factor(self, step: int) -> float:
        return self.final_lr_ratio ** self.fraction()

    def validate(self, done: int) -> bool:
        passed = int(self.fraction() * (self.validations + 1))  # marks at k / (validations + 1)
        if passed < self.next_validation or passed > self.validations:
            return False
        self.next_validation = passed + 1
        return True

    def last(self, done: int) -> bool:
        """Time to stop; at least one step is taken, whatever the budget."""
        over = time.monotonic() >= self.train_end
        return over or (self.max_steps is not None and done >= self.max_steps)

    def show(self, bar: tqdm, done: int, loss: float) -> None:
        seconds = time.monotonic() - self.train_start
        rate = done / seconds if seconds > 0 else 0.0
        bar.n = min(round(self.elapsed()), bar.total)
        left = max(0.0, self.left())
        bar.set_description_str(
            f"step {done}, loss {loss:.3f}, {rate:.2f} steps/s, "
            f"{_clock(left)} left of {_clock(self.seconds)}",
            refresh=True,
        )


def _clock(seconds: float) -> str:
    minutes, s = divmod(round(seconds), 60)
    return f"{minutes}:{s:02d}"
