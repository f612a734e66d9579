"""A small progress bar for the command-line tools (simulate, train, replay, eval).

One line, redrawn in place on a terminal; on a pipe or in CI it prints a plain line every
``log_every_s`` seconds instead, so logs stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Counts work done: ``with Progress(total, 'frames') as bar: bar.update(1, loss=0.3)``."""

    def __init__(
        self,
        total: int | None,
        unit: str = 'it',
        *,
        desc: str = '',
        stream: TextIO | None = None,
        log_every_s: float = 10.0,
        enabled: bool = True,
    ) -> None:
        self.total = total
        self.unit = unit
        self.desc = desc
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.count = 0
        self.fields: dict[str, str] = {}
        self._start = time.monotonic()
        self._last_draw = 0.0
        self._drawn_count = -1
        self._log_every_s = log_every_s
        self._tty = bool(getattr(self.stream, 'isatty', lambda: False)())

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def rate(self) -> float:
        """Units per second since the start."""
        elapsed = time.monotonic() - self._start
        return self.count / elapsed if elapsed > 0 else 0.0

    def update(self, n: int = 1, **fields: float | int | str) -> None:
        """Add ``n`` units done; ``fields`` (e.g. loss terms) are shown beside the count."""
        self.count += n
        for key, value in fields.items():
            self.fields[key] = f'{value:.4g}' if isinstance(value, float) else str(value)
        now = time.monotonic()
        interval = 0.2 if self._tty else self._log_every_s
        if now - self._last_draw >= interval or self.count == self.total:
            self._draw(final=False)
            self._last_draw = now

    def line(self) -> str:
        """The current status as one line of text."""
        total = f'/{self.total}' if self.total is not None else ''
        pct = f' {100.0 * self.count / self.total:5.1f}%' if self.total else ''
        extra = ' '.join(f'{k}={v}' for k, v in self.fields.items())
        prefix = f'{self.desc}: ' if self.desc else ''
        return (
            f'{prefix}{self.count}{total} {self.unit}{pct} {self.rate:.2f} {self.unit}/s {extra}'
        )

    def _draw(self, final: bool) -> None:
        if not self.enabled:
            return
        self._drawn_count = self.count
        if self._tty:
            self.stream.write('\r' + self.line().ljust(100)[:160] + ('\n' if final else ''))
        else:
            self.stream.write(self.line().rstrip() + '\n')
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state once (a pipe gets no repeat of a line already written)."""
        if self._tty or self._drawn_count != self.count:
            self._draw(final=True)
        self.enabled = False
