"""QoS profiles of the RF-Annotate topics, one function per role (docs/ros.md explains why).

- Sensor inputs (colour, depth, camera_info, pose) are reliable by default, as the RealSense
  driver and ``rf-annotate play`` publish them; ``best_effort`` subscribes to drivers that
  publish best effort (a reliable subscriber would not match them). Either way the queue is
  deep enough for a burst of frames while the node is busy.
- The internal topics (tag reads, synchronised frames, frame instances, tracks) are reliable
  with deep queues: the online answer equals the offline one only if no frame and no tag
  read is lost between the nodes.
- Outputs for people and recorders (labelled mask, instances, overlay) are reliable, which
  also serves best-effort subscribers such as rviz2 or Foxglove.
- Latched state (/tf_static, the assignments, the latest tracks) is transient local, so a
  node that starts late still gets it.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from rf_annotate_core.errors import ConfigError

RELIABILITIES = {'reliable': ReliabilityPolicy.RELIABLE,
                 'best_effort': ReliabilityPolicy.BEST_EFFORT}


def _depth(depth: int, role: str) -> int:
    if int(depth) < 1:
        msg = f'{role} queue depth must be >= 1, got {depth}'
        raise ConfigError(msg)
    return int(depth)


def reliability(name: str) -> ReliabilityPolicy:
    """The reliability policy called ``name`` ('reliable' or 'best_effort')."""
    try:
        return RELIABILITIES[name]
    except KeyError:
        msg = f'Unknown reliability {name!r}; use one of {", ".join(RELIABILITIES)}'
        raise ConfigError(msg) from None


def sensor(depth: int = 30, reliability_name: str = 'reliable') -> QoSProfile:
    """Camera images, camera_info and poses from a driver or a bag player."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth, 'sensor'),
                      reliability=reliability(reliability_name),
                      durability=DurabilityPolicy.VOLATILE)


def internal(depth: int = 100) -> QoSProfile:
    """Topics between the RF-Annotate nodes: nothing may be lost at 1x playback."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth, 'internal'),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def output(depth: int = 30) -> QoSProfile:
    """Per-frame results (labelled mask, instances, overlay)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth, 'output'),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched(depth: int = 1) -> QoSProfile:
    """State that a late subscriber needs (assignments, latest tracks)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth, 'latched'),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def tf_static(depth: int = 100) -> QoSProfile:
    """/tf_static: reliable, transient local; deep so that every broadcaster's message stays."""
    return latched(depth)
