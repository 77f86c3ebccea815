"""The training loop's progress bar: a rich bar on stderr with the live loss."""

from __future__ import annotations

from typing import Any


class ProgressBar:
    """A rich progress bar on stderr with the live loss (a no-op when disabled)."""

    def __init__(self, label: str, total: int, done: int, enabled: bool):
        """``total`` steps, ``done`` of them already (a resumed run starts part-way)."""
        self.enabled = enabled
        self.total = total
        self.val: float | None = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn(f"[bold]{label}[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"),
            TextColumn("val {task.fields[val]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self.task = self.progress.add_task(label, total=total, completed=done, loss="-", val="-")

    def __enter__(self) -> ProgressBar:
        if self.enabled:
            self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.enabled:
            self.progress.stop()

    def update(self, done: int, loss: float) -> None:
        if self.enabled:
            self.progress.update(self.task, completed=done, loss=f"{loss:.4f}")

    def note(self, val: float | None) -> None:
        if self.enabled and val is not None:
            self.progress.update(self.task, val=f"{val:.4f}")

    def reset(self, done: int) -> None:
        if self.enabled:
            self.progress.update(self.task, completed=done)
