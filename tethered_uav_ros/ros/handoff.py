"""Direct in-process handoff of a topic between nodes composed into one process.

The nodes of the composed process (``ros/composition.py``) still publish every topic (the
bag, the bridge and any other process get them as before) and each stays startable alone.
For a topic named here whose publisher and subscribers are nodes of the same process on the
same thread (the events loop of :class:`~tethered_uav_ros.ros.process.ComposedProcess`), a
message published by the upstream node is also handed to the downstream node's subscription
callback at once, in the publishing call, as the same message object; the downstream node's
own subscription of that topic is destroyed, so it gets each message exactly once.

What that saves, per message and subscriber: the DDS take and deserialisation, the
executor's dispatch, and the wait for the events loop's next turn; and nothing is dropped by
a full depth-5 sensor queue when the thread got no core for a while (the limit of the 250 Hz
flight with delivery over topics, ``docs/launching.md`` "Composed fast path").

The rules that keep it correct:

- only the forward chain of one sample, ``imu/data`` (imu_ingest -> estimator, controller)
  and ``tether/state`` (estimator -> controller), is handed off by default: a callback
  handed a message must not publish back into the node that is still inside the publishing
  call (``controller/compensator`` -> estimator would re-enter the estimator's IMU callback
  half-way), so a topic is refused when its subscriber publishes a topic its publisher
  subscribes to through the handoff;
- one publisher per topic in the whole stack: the downstream node no longer subscribes the
  topic over DDS, so a publisher in another process would not reach it (the stack has one
  publisher of each of these topics);
- the receiving callback gets the message before it is published (the command leaves
  earlier); the nodes treat received messages as read-only, so sharing the object is safe;
- raw subscriptions (``raw=True``: bytes) and different message types are left alone;
- a node on the wait-set thread (the bridge) is never linked: its callbacks run on another
  thread.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

from rclpy.node import Node

#: The topics handed off by default (relative names; the forward chain of an IMU sample).
DEFAULT_TOPICS = ('imu/data', 'tether/state')


@dataclass(frozen=True)
class Link:
    """One handed-off topic: its resolved name, its publisher node and subscriber nodes."""

    topic: str
    publisher: str
    subscribers: tuple[str, ...]

    def describe(self) -> str:
        """``/tether/imu/data: imu_ingest -> estimator, controller``."""
        return f'{self.topic}: {self.publisher} -> {", ".join(self.subscribers)}'


def _resolved(node: Node, topic: str) -> str:
    return node.resolve_topic_name(topic)


def _publish_and_hand_off(publish: Callable, callbacks: Sequence[Callable]) -> Callable:
    def publish_handed_off(msg) -> None:
        for callback in callbacks:
            callback(msg)
        publish(msg)

    return publish_handed_off


def link_in_process(nodes: Iterable[Node], topics: Sequence[str] = DEFAULT_TOPICS
                    ) -> list[Link]:
    """Hand ``topics`` off between ``nodes`` (all on one thread); the links made.

    Call before the nodes are added to an executor (their subscriptions change). A topic
    with no publisher among ``nodes``, more than one, or no subscriber among the others is
    left to DDS.

    :raises ValueError: a topic whose subscriber would publish back into its publisher
        through another handed-off topic (module docstring).
    """
    nodes = list(nodes)
    links: list[Link] = []
    plans = []
    for topic in topics:
        publishers = [(node, pub) for node in nodes for pub in node.publishers
                      if pub.topic_name == _resolved(node, topic)]
        if len(publishers) != 1:
            continue
        source, publisher = publishers[0]
        taken = [(node, sub) for node in nodes if node is not source
                 for sub in node.subscriptions
                 if sub.topic_name == publisher.topic_name and not sub.raw
                 and sub.msg_type is publisher.msg_type]
        if taken:
            plans.append((source, publisher, taken))
    for source, publisher, taken in plans:
        for other_source, other_publisher, other_taken in plans:
            back = other_source is not source and any(n is other_source for n, _ in taken) \
                and any(n is source for n, _ in other_taken)
            if back:
                raise ValueError(f'handoff of {publisher.topic_name} and '
                                 f'{other_publisher.topic_name}: {other_source.get_name()} '
                                 f'would publish back into {source.get_name()} within its '
                                 'own callback')
    for source, publisher, taken in plans:
        callbacks = [sub.callback for _, sub in taken]
        for node, sub in taken:
            node.destroy_subscription(sub)
        publisher.publish = _publish_and_hand_off(publisher.publish, callbacks)
        links.append(Link(publisher.topic_name, source.get_name(),
                          tuple(node.get_name() for node, _ in taken)))
    return links
