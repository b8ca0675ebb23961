"""Valid messages for the codec's tests: an observation whose inbox holds an envelope of every
radio payload, a command, a report and telemetry (test_messages and test_codec_fuzz start here)."""

from __future__ import annotations

import numpy as np

from comms.messages import (
    Beacon,
    Command,
    Detections,
    Envelope,
    LatencyShare,
    Observation,
    Telemetry,
    TickReport,
)


def examples():
    share = LatencyShare(np.arange(6, dtype=np.uint8), np.arange(6, dtype=np.int32) - 1)
    inbox = (
        Envelope("ugv-1", 4, Beacon((3, 4))),
        Envelope("ugv-1", 4, share, to="ugv-0"),
        Envelope("uav", 4, Detections(4, ((0, 1, 2), (3, 9, 9)))),
    )
    return [
        Observation("ugv-0", 5, (1, 2), inbox, (), ((0, 1, 2),)),
        Command("ugv-0", 5, (1, 0, 3), inbox[:1]),
        TickReport(
            6,
            0.5,
            np.zeros((2, 2), np.int32),
            (3, 3),
            np.ones((4, 5), np.uint8),
            (("ugv-0", "ugv-1"),),
            10,
            4,
            5,
            1,
            2,
            3,
        ),
        Telemetry(
            "ugv-0", 5, 0.01, np.ones((3, 2), np.int32), np.zeros((2, 4, 2), np.int32), np.zeros(2)
        ),
    ]
