"""The progress bar counts, reports a rate and shows the fields it is given."""

from __future__ import annotations

import io

from topnet_ros.commands.progress import Progress


def test_counts_fields_and_final_line_on_a_pipe() -> None:
    stream = io.StringIO()  # not a tty: plain lines
    with Progress(4, 'frames', desc='simulate', stream=stream, log_every_s=1e9) as bar:
        for i in range(4):
            bar.update(1, loss=0.5 / (i + 1))
    lines = stream.getvalue().splitlines()
    # With a huge interval only the final count is drawn, and close() does not repeat it.
    assert len(lines) == 1
    assert lines[-1].startswith('simulate: 4/4 frames 100.0%')
    assert 'loss=0.125' in lines[-1]
    assert bar.count == 4 and bar.rate > 0


def test_disabled_prints_nothing() -> None:
    stream = io.StringIO()
    with Progress(None, 'scans', stream=stream, enabled=False) as bar:
        bar.update(3)
    assert stream.getvalue() == '' and bar.count == 3
    assert '3 scans' in bar.line()
