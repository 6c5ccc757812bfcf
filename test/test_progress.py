"""tools/progress: style selection, the bar and status-line texts, timing, the CLI filter.

A fake clock drives every time-dependent case, so nothing depends on how fast the machine is.
"""

from __future__ import annotations

import io
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tethered_uav_ros.tools import progress as pg

PROGRESS_PY = Path(pg.__file__)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_style_follows_the_terminal_unless_the_environment_or_the_caller_chooses(monkeypatch):
    monkeypatch.delenv(pg.ENV_VAR, raising=False)
    assert pg.resolve_style('auto', Tty()) == 'bar'
    assert pg.resolve_style('auto', io.StringIO()) == 'off'
    monkeypatch.setenv(pg.ENV_VAR, 'lines')
    assert pg.resolve_style('auto', io.StringIO()) == 'lines'
    assert pg.resolve_style('auto', Tty()) == 'lines'
    assert pg.resolve_style('off', Tty()) == 'off'
    monkeypatch.setenv(pg.ENV_VAR, 'nonsense')
    assert pg.resolve_style('auto', Tty()) == 'bar'
    with pytest.raises(ValueError, match='style'):
        pg.resolve_style('loud', Tty())


def test_remaining_time_is_elapsed_scaled_by_the_fraction_left():
    assert pg.remaining_s(10, 40, 8.0) == pytest.approx(24.0)
    assert pg.remaining_s(40, 40, 8.0) == 0.0
    for done, total in ((0, 40), (5, None)):
        assert pg.remaining_s(done, total, 8.0) != pg.remaining_s(done, total, 8.0)  # NaN
    assert pg.format_duration(59.4) == '0:59'
    assert pg.format_duration(3725.0) == '1:02:05'
    assert pg.format_duration(float('nan')) == '?'


def test_lines_style_prints_a_status_per_period_and_a_final_line():
    clock, out = FakeClock(), io.StringIO()
    with pg.Progress(40, 'bench', style='lines', stream=out, period_s=10.0, unit='runs',
                     clock=clock) as progress:
        for _ in range(40):
            clock.now += 1.0
            progress.advance()
    lines = out.getvalue().splitlines()
    # One at the start, one each 10 s of the 40 s run, and the final one.
    assert lines[0] == 'bench: 0/40 runs (0 %), 0 s elapsed'
    assert lines[1] == 'bench: 10/40 runs (25 %), 10 s elapsed, ~30 s left'
    assert lines[-1] == 'bench: 40/40 runs (100 %), 40 s elapsed'
    assert len(lines) == 6


def test_bar_is_redrawn_in_place_and_replaced_by_the_final_line():
    clock, out = FakeClock(), Tty()
    progress = pg.Progress(4, 'replay', style='bar', stream=out, unit='frames', clock=clock)
    clock.now += 1.0
    progress.advance(status='frame 1')
    text = progress.bar(width=200)
    assert re.match(r'replay \[#{6}\.{18}\]  25 % 1/4 frames  0:01 elapsed, ~0:03 left  '
                    r'frame 1$', text), text
    progress.close()
    written = out.getvalue()
    assert written.count('\r\x1b[K') >= 2
    assert written.endswith('replay: 1/4 frames (25 %), 1 s elapsed; frame 1\n')


def test_print_goes_above_the_bar(capsys):
    clock, out = FakeClock(), Tty()
    with pg.Progress(2, 'runs', style='bar', stream=out, clock=clock) as progress:
        progress.print('result line')
        progress.advance()
    assert capsys.readouterr().out == 'result line\n'
    # The bar was cleared before the line and redrawn after it.
    assert '\r\x1b[K' in out.getvalue()


def test_off_style_writes_nothing_and_unknown_totals_count_only():
    out = io.StringIO()
    with pg.Progress(10, 'quiet', style='off', stream=out) as progress:
        progress.advance(3)
    assert out.getvalue() == ''
    clock, out = FakeClock(), io.StringIO()
    with pg.Progress(None, 'pip', style='lines', stream=out, clock=clock) as progress:
        clock.now += 12.0
        progress.advance(5, status='numpy')
    assert out.getvalue().splitlines()[-1] == 'pip: 5, 12 s elapsed; numpy'
    with pytest.raises(ValueError, match='total'):
        pg.Progress(-1, 'bad')


def test_track_counts_an_iterable():
    out = io.StringIO()
    assert list(pg.track([1, 2, 3], 'items', style='lines', stream=out)) == [1, 2, 3]
    assert out.getvalue().splitlines()[-1].startswith('items: 3/3 (100 %)')


def test_the_file_runs_as_a_script_before_the_package_is_installed(tmp_path):
    # setup_venv.sh runs the file itself (standard library only) on pip's output.
    log = tmp_path / 'pip.log'
    text = 'Collecting numpy==2.4.6\n  Using cached numpy.whl\nCollecting scipy==1.17.1\nok\n'
    result = subprocess.run(
        [sys.executable, '-I', str(PROGRESS_PY), '--label', 'setup_venv', '--count',
         '^Collecting ', '--item', r'^Collecting (\S+)', '--log', str(log), '--style',
         'lines'], input=text, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert log.read_text() == text
    assert result.stderr.splitlines()[-1].startswith('setup_venv: 2, ')
    assert result.stderr.splitlines()[-1].endswith('; scipy==1.17.1')
