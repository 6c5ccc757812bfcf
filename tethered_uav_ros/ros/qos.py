"""QoS profiles by role: every publisher and subscription of the package uses one of these."""

from __future__ import annotations

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

#: Sensor streams: keep-last 5, best effort, volatile (a late or lost sample is not resent).
SENSOR: QoSProfile = qos_profile_sensor_data
#: Sensor streams a node must not lose when it is briefly late and that it does not act on in
#: real time (the recorder): best effort and volatile like :data:`SENSOR`, with a deeper queue
#: (depth 50: 0.5 s of a 100 Hz stream). Depth does not enter QoS compatibility, so these
#: subscribers match every :data:`SENSOR` publisher. Not for a real-time consumer: the
#: estimator with it worked through stale backlogs and a SITL flight diverged.
SENSOR_BUFFERED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                             reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
#: Commands: reliable, depth 1 (only the newest command matters).
COMMAND = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
#: Latched data a late joiner needs (active configuration): reliable, transient local, depth 1.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Latched events whose every change matters (``operation/phase``): as :data:`LATCHED`, depth
#: 20, so phases that change within one executor turn of a loaded subscriber are all
#: delivered in order (depth 1 dropped a 60 ms descent between two mission turns); a late
#: joiner gets the recent ones. Compatible with :data:`LATCHED` on either side.
LATCHED_EVENTS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Diagnostics: reliable so a monitor sees every status array; a few in flight at most.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
