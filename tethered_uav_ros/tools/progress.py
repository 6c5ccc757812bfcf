"""Progress of long runs: a bar on a terminal, a periodic one-line status when asked, else quiet.

Used by the bag analysis, the benchmarks, the mission's wait for the stack and campaign
scripts::

    from tethered_uav_ros.tools.progress import Progress

    with Progress(len(cases), 'bench_controllers') as progress:
        for case in cases:
            run(case)
            progress.print(f'{case}: done')   # a result line above the bar
            progress.advance()

A pool of workers (a campaign) calls :meth:`Progress.advance` from the thread that collects
the results (every method takes a lock), with a running figure in the status::

    with Progress(len(jobs), 'campaign', unit='runs') as progress:
        for future in concurrent.futures.as_completed(futures):
            ok += future.result().success
            progress.advance(status=f'{ok} succeeded')

The style follows the stream (standard error by default) unless chosen:

- ``bar``: redrawn in place on a terminal (``label [#####.....] 12/40 30 %  0:08 elapsed,
  ~0:19 left``), at most every :data:`BAR_REDRAW_S`;
- ``lines``: one line every ``period_s`` and one at the end (``label: 12/40 (30 %), 8 s
  elapsed, ~19 s left``), for logs and CI;
- ``off``: nothing.

``auto`` (the default) is ``bar`` when the stream is a terminal and ``off`` otherwise; the
environment variable :data:`ENV_VAR` (``bar``, ``lines``, ``off`` or ``auto``) overrides the
default for every progress display of a process tree, which is how a user asks for status lines
in a log (``TETHERED_UAV_PROGRESS=lines scripts/run_sim.sh``). The remaining time is the
elapsed time scaled by the fraction left (a constant rate; no estimate before the first step).
A total of ``None`` shows a count and the elapsed time only.

Only the standard library is used, so ``scripts/setup_venv.sh`` runs this file as a script
before anything is installed: ``python progress.py --label L [--total N] [--count REGEX]
[--item REGEX] [--log FILE]`` reads lines on standard input, counts those matching
``--count`` (every line by default), shows the text captured by ``--item`` as the current item,
and copies every line to ``--log``.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import sys
import threading
import time
from typing import Callable, Iterable, Iterator, TextIO, TypeVar

#: Environment variable that chooses the style of every progress display (``STYLES``).
ENV_VAR = 'TETHERED_UAV_PROGRESS'
STYLES = ('auto', 'bar', 'lines', 'off')
#: Shortest interval between two redraws of a bar [s]: a fast loop does not flood the terminal.
BAR_REDRAW_S = 0.2
#: Default interval of the ``lines`` style [s].
DEFAULT_PERIOD_S = 10.0
_BAR_WIDTH = 24

T = TypeVar('T')


def resolve_style(style: str, stream: TextIO) -> str:
    """The effective style (``bar``, ``lines`` or ``off``) of ``style`` on ``stream``.

    ``auto`` takes :data:`ENV_VAR` when it is set to a style, else ``bar`` on a terminal and
    ``off`` otherwise; an explicit style is kept.
    """
    if style not in STYLES:
        raise ValueError(f'progress style {style!r}: must be one of {STYLES}')
    if style == 'auto':
        wanted = os.environ.get(ENV_VAR, 'auto').strip().lower()
        if wanted in STYLES and wanted != 'auto':
            return wanted
        isatty = getattr(stream, 'isatty', None)
        return 'bar' if isatty is not None and isatty() else 'off'
    return style


def format_duration(seconds: float) -> str:
    """``m:ss`` (or ``h:mm:ss``) of a duration [s]; ``?`` when it is not finite."""
    if not math.isfinite(seconds) or seconds < 0.0:
        return '?'
    whole = int(round(seconds))
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    return f'{hours}:{minutes:02d}:{secs:02d}' if hours else f'{minutes}:{secs:02d}'


def remaining_s(done: float, total: float | None, elapsed_s: float) -> float:
    """Time left [s] at a constant rate: ``elapsed (total - done) / done`` (NaN if unknown)."""
    if total is None or done <= 0.0 or elapsed_s <= 0.0:
        return math.nan
    return max(0.0, elapsed_s * (total - done) / done)


class Progress:
    """A progress display of ``total`` steps (module docstring); thread-safe.

    Args:
        total: number of steps (``None``: unknown, a count only).
        label: what runs, first on every line.
        style: ``auto``, ``bar``, ``lines`` or ``off``.
        stream: where the display goes (standard error by default; results printed with
            :meth:`print` go to standard output).
        period_s: interval of the ``lines`` style [s].
        unit: word after the count (``frames``, ``runs``; empty by default).
        clock: monotonic time source [s] (tests pass a fake one).
    """

    def __init__(self, total: int | float | None, label: str, *, style: str = 'auto',
                 stream: TextIO | None = None, period_s: float = DEFAULT_PERIOD_S,
                 unit: str = '', clock: Callable[[], float] = time.monotonic) -> None:
        if total is not None and not (math.isfinite(total) and total >= 0):
            raise ValueError(f'Progress total={total!r}: must be a finite number >= 0 or None')
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'Progress period_s={period_s!r}: must be > 0 s')
        self.total = total
        self.label = label
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.style = resolve_style(style, self.stream)
        self.period_s = float(period_s)
        self._clock = clock
        self._start = clock()
        self._done = 0.0
        self._status = ''
        self._last_draw = -math.inf
        self._drawn = False
        self._closed = False
        self._lock = threading.Lock()

    # --- state -----------------------------------------------------------------------------

    @property
    def done(self) -> float:
        """Steps done so far."""
        return self._done

    @property
    def elapsed_s(self) -> float:
        """Time since the display was created [s]."""
        return self._clock() - self._start

    def advance(self, steps: float = 1.0, status: str | None = None) -> None:
        """Count ``steps`` more steps done (and set the status text, if given)."""
        with self._lock:
            self._done += steps
            if status is not None:
                self._status = status
            self._maybe_draw()

    def update(self, done: float, status: str | None = None) -> None:
        """Set the number of steps done (and the status text, if given)."""
        with self._lock:
            self._done = float(done)
            if status is not None:
                self._status = status
            self._maybe_draw()

    def set_status(self, status: str) -> None:
        """Set the text shown after the numbers (the current item, a running result)."""
        with self._lock:
            self._status = status
            self._maybe_draw()

    # --- text ------------------------------------------------------------------------------

    def line(self) -> str:
        """The status line of the ``lines`` style (also the final line of every style)."""
        elapsed = self.elapsed_s
        count = self._count_text()
        if self.total:
            count += f' ({100.0 * min(self._done / self.total, 1.0):.0f} %)'
        text = f'{self.label}: {count}, {_seconds(elapsed)} elapsed'
        left = remaining_s(self._done, self.total, elapsed)
        if math.isfinite(left) and not self._closed:
            text += f', ~{_seconds(left)} left'
        if self._status:
            text += f'; {self._status}'
        return text

    def bar(self, width: int | None = None) -> str:
        """The bar of the ``bar`` style, cut to ``width`` characters (the terminal's)."""
        elapsed = self.elapsed_s
        if self.total:
            fraction = min(max(self._done / self.total, 0.0), 1.0)
            filled = int(round(fraction * _BAR_WIDTH))
            gauge = f'[{"#" * filled}{"." * (_BAR_WIDTH - filled)}] {100.0 * fraction:3.0f} %'
        else:
            gauge = ''
        text = f'{self.label} {gauge} {self._count_text()}  {format_duration(elapsed)} elapsed'
        left = remaining_s(self._done, self.total, elapsed)
        if math.isfinite(left):
            text += f', ~{format_duration(left)} left'
        if self._status:
            text += f'  {self._status}'
        width = width or shutil.get_terminal_size((100, 20)).columns
        return text[:max(width - 1, 10)]

    def _count_text(self) -> str:
        done = _number(self._done)
        count = done if self.total is None else f'{done}/{_number(self.total)}'
        return f'{count} {self.unit}' if self.unit else count

    # --- drawing ---------------------------------------------------------------------------

    def _maybe_draw(self, force: bool = False) -> None:
        if self.style == 'off' or self._closed:
            return
        now = self._clock()
        interval = BAR_REDRAW_S if self.style == 'bar' else self.period_s
        if not force and now - self._last_draw < interval:
            return
        self._last_draw = now
        if self.style == 'bar':
            self.stream.write('\r\x1b[K' + self.bar())
            self._drawn = True
        else:
            self.stream.write(self.line() + '\n')
        self.stream.flush()

    def _clear_bar(self) -> None:
        if self.style == 'bar' and self._drawn:
            self.stream.write('\r\x1b[K')
            self.stream.flush()
            self._drawn = False

    def print(self, text: str, file: TextIO | None = None) -> None:
        """Print ``text`` (standard output by default) above the bar, then redraw it."""
        with self._lock:
            self._clear_bar()
            out = sys.stdout if file is None else file
            out.write(text + '\n')
            out.flush()
            if not self._closed:
                self._maybe_draw(force=self.style == 'bar')

    def close(self, status: str | None = None) -> None:
        """End the display: a bar is replaced by the final line; ``lines`` prints it."""
        with self._lock:
            if self._closed:
                return
            if status is not None:
                self._status = status
            self._closed = True
            if self.style == 'off':
                return
            self._clear_bar()
            self.stream.write(self.line() + '\n')
            self.stream.flush()

    def __enter__(self) -> 'Progress':
        with self._lock:
            self._maybe_draw(force=True)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def track(items: Iterable[T], label: str, total: int | None = None,
          **options: object) -> Iterator[T]:
    """Yield ``items`` while a :class:`Progress` counts them (``total`` from ``len``)."""
    if total is None and hasattr(items, '__len__'):
        total = len(items)  # type: ignore[arg-type]
    with Progress(total, label, **options) as progress:  # type: ignore[arg-type]
        for item in items:
            yield item
            progress.advance()


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f'{value:.1f}'


def _seconds(value: float) -> str:
    return f'{value:.0f} s' if value < 100.0 else format_duration(value)


def filter_lines(lines: Iterable[str], progress: Progress, count: re.Pattern | None,
                 item: re.Pattern | None, log: TextIO | None) -> int:
    """Count the ``lines`` matching ``count`` on ``progress``; returns the number counted."""
    counted = 0
    for raw in lines:
        if log is not None:
            log.write(raw)
        text = raw.rstrip('\n')
        status = None
        if item is not None:
            match = item.search(text)
            if match:
                status = match.group(1) if match.groups() else match.group(0)
        if count is None or count.search(text):
            counted += 1
            progress.advance(1, status)
        elif status is not None:
            progress.set_status(status)
    return counted


def main(argv: list[str] | None = None) -> int:
    """Command-line filter (module docstring); exit status 0."""
    parser = argparse.ArgumentParser(prog='progress', description=__doc__.split('\n\n')[0])
    parser.add_argument('--label', required=True, help='first word of the display')
    parser.add_argument('--total', type=float, default=None, help='expected count (optional)')
    parser.add_argument('--count', default=None, help='regex of the lines that count a step')
    parser.add_argument('--item', default=None,
                        help='regex whose group 1 (or match) is shown as the current item')
    parser.add_argument('--unit', default='', help='word after the count')
    parser.add_argument('--log', default=None, help='copy every input line to this file')
    parser.add_argument('--style', default='auto', choices=STYLES)
    parser.add_argument('--period', type=float, default=DEFAULT_PERIOD_S,
                        help='seconds between status lines (lines style)')
    args = parser.parse_args(argv)
    count = re.compile(args.count) if args.count else None
    item = re.compile(args.item) if args.item else None
    log = open(args.log, 'w') if args.log else None
    try:
        with Progress(args.total, args.label, style=args.style, period_s=args.period,
                      unit=args.unit) as progress:
            filter_lines(sys.stdin, progress, count, item, log)
    finally:
        if log is not None:
            log.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
