"""Time of ``GimbalLineParser.feed`` on floods of garbage and on valid lines, by input size.

Prints the median time of one feed for 16, 64 and 256 KiB and the ratio of each size to the
previous one: a linear parser shows ratios near 4 (the input grows 4x), a quadratic one 16.
Usage: ``python benchmarks/bench_gimbal_parser.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

from tethered_uav_ros.protocols.gimbal_board import (GimbalBoardCalibration, GimbalCalibration,
                                                     GimbalFrame, GimbalLineParser,
                                                     encode_gimbal_line)

SIZES_KIB = (16, 64, 256)


def valid_lines(size: int) -> bytes:
    """Valid consecutive lines, ``size`` bytes or just over."""
    chunks, total, seq = [], 0, 0
    while total < size:
        line = encode_gimbal_line(GimbalFrame(seq % 65536, seq * 5000 % 2 ** 32, 1000, 2000, 0))
        chunks.append(line)
        total += len(line)
        seq += 1
    return b''.join(chunks)


PATTERNS = {
    "'$' flood": lambda size: b'$' * size,
    "'$G' flood": lambda size: (b'$G' * size)[:size],
    "'$\\n' flood (empty lines)": lambda size: (b'$\n' * size)[:size],
    'valid lines': valid_lines,
}


def time_feed(data: bytes, repeats: int) -> float:
    """Median seconds of one feed of ``data`` into a fresh parser."""
    calibration = GimbalCalibration(zero_offset_counts=0, direction=1, counts_per_rev=4096)
    times = []
    for _ in range(repeats):
        parser = GimbalLineParser(GimbalBoardCalibration(calibration, calibration))
        start = time.perf_counter()
        parser.feed(data)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=5)
    args = parser.parse_args()
    for name, make in PATTERNS.items():
        previous = None
        cells = []
        for kib in SIZES_KIB:
            seconds = time_feed(make(kib * 1024), args.repeats)
            ratio = '' if previous is None else f' (x{seconds / previous:.1f})'
            cells.append(f'{kib} KiB {seconds * 1e3:8.2f} ms{ratio}')
            previous = seconds
        print(f'{name:28s} ' + '   '.join(cells))


if __name__ == '__main__':
    main()
