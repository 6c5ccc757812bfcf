"""The gimbal driver without ROS: its configuration and the stamps of the lines of one read.

The node ``tethered_uav_ros.nodes.gimbal_driver`` feeds the bytes of the encoder board to
:class:`~tethered_uav_ros.protocols.gimbal_board.GimbalLineParser` and publishes the samples
(see ``docs/nodes_drivers.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

from tethered_uav_ros.core.specs import check_fields, param, require
from tethered_uav_ros.protocols.gimbal_board import (DEVICE_TIME_MODULUS, MAX_COUNTS,
                                                     GimbalCalibration, GimbalSample)

MAX_BACKDATE_S = 1.0
"""Lines of one read further apart than this on the device clock (a board reset in between)
are stamped with the receive time instead of being backdated."""

MIN_RATE_FRACTION = 0.8
"""Diagnostics warn when the accepted-line rate is below this fraction of expected_rate_hz
(20 % leaves room for the rate meter's window quantisation at low rates)."""


@dataclass(frozen=True)
class EncoderAxisConfig:
    """Calibration parameters of one encoder axis (``elevation.*``, ``azimuth.*``).

    See :class:`~tethered_uav_ros.protocols.gimbal_board.GimbalCalibration`.
    """

    zero_offset_counts: int = param(0, description='raw reading at angle zero (must be < '
                                    'counts_per_rev)', unit='counts', min=0, max=MAX_COUNTS)
    direction: int = param(1, description='+1 when the counts grow with the angle, else -1',
                           unit='sign', choices=(1, -1))
    counts_per_rev: int = param(4096, description='encoder counts per revolution',
                                unit='counts', min=2, max=MAX_COUNTS + 1)

    def __post_init__(self) -> None:
        check_fields(self)
        require(self.zero_offset_counts < self.counts_per_rev, 'zero_offset_counts',
                self.zero_offset_counts, f'must be < counts_per_rev ({self.counts_per_rev})')

    def calibration(self) -> GimbalCalibration:
        """The protocol's counts -> angle calibration of this axis."""
        return GimbalCalibration(zero_offset_counts=self.zero_offset_counts,
                                 direction=self.direction, counts_per_rev=self.counts_per_rev)


@dataclass(frozen=True)
class GimbalDriverConfig:
    """The gimbal driver's read loop and health thresholds.

    Attributes:
        expected_rate_hz: line rate the board is configured for (diagnostics) [Hz].
        stale_timeout_s: age of the last published sample reported STALE [s].
        read_timeout_s: longest wait of the device thread for port data [s]; bounds the
            time a stop waits for the thread.
    """

    expected_rate_hz: float = param(200.0, description='line rate the board is configured '
                                    'for', unit='Hz', min=1.0, max=1000.0, tunable=True)
    stale_timeout_s: float = param(0.1, description='age of the last published sample after '
                                   'which diagnostics report STALE', unit='s', min=0.001,
                                   max=60.0, tunable=True)
    read_timeout_s: float = param(0.05, description='longest wait of the device thread for '
                                  'port data; bounds the time a stop waits for the thread',
                                  unit='s', min=0.001, max=1.0)

    def __post_init__(self) -> None:
        check_fields(self)


def backdates_ns(samples: list[GimbalSample]) -> list[int]:
    """How much earlier than the receive time each sample of one read is stamped [ns].

    The newest sample gets 0; an older one its device-clock distance to the newest
    (``device_time_us`` differences modulo 2^32), or 0 when that exceeds
    :data:`MAX_BACKDATE_S` (the board was reset in between).
    """
    if not samples:
        return []
    newest_us = samples[-1].device_time_us
    backdates = []
    for sample in samples:
        behind_us = (newest_us - sample.device_time_us) % DEVICE_TIME_MODULUS
        backdates.append(behind_us * 1000 if behind_us <= MAX_BACKDATE_S * 1e6 else 0)
    return backdates
