"""rfid_reader: publishes /rfid/tag_reads (rf_annotate_msgs/TagReadArray).

Sources (parameter ``source``):

- ``replay``: the tag reads of a recording, with their recorded timing (``rate`` scales it).
- ``m6e``: a ThingMagic Mercury6e on a serial port (``rf_annotate_core.m6e``); reads are
  batched every ``publish_period_s``. Errors are logged and the reader is reconnected with
  exponential back-off; the node never exits because of the reader.
- ``llrp``: an LLRP reader on the network (Impinj Speedway R420/R220, R700;
  ``rf_annotate_core.llrp``, set up through sllurp) at ``host`` (``llrp_port`` 5084): phase
  from Impinj's RF phase angle, frequency from the reader's own hop table, stamps from the
  reader's clock aligned with the host's. Dropped connections, reboots and silent links are
  reconnected with back-off; malformed reports are dropped and counted.

Reads without a usable phase or frequency are dropped and counted.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rclpy.node import Node

from rf_annotate_core import conversions as cv
from rf_annotate_core.errors import BagError, ConfigError, RFAnnotateError
from rf_annotate_core.types import TagReads
from rf_annotate_core.typestore import TAG_READ_ARRAY
from rf_annotate_ros import qos
from rf_annotate_ros._node_utils import DropCounter, declare_config, run_node

SOURCES = ('replay', 'm6e', 'llrp')
MATCH_SETTLE_S = 0.5
"""Wait after the subscribers matched, so that their side has matched this writer too (s)."""


@dataclass(frozen=True)
class ReaderConfig:
    """Parameters of rfid_reader.

    Attributes:
        source: 'm6e' (serial reader), 'llrp' (network reader) or 'replay' (tag reads of a
            recording).
        topic: Output topic.
        queue_depth: Publisher queue (reliable).
        antenna_frame: header.frame_id of published reads (m6e; replay keeps the recorded one).
        bag: Recording to replay (rosbag2 directory or file).
        bag_topic: Topic of the tag reads in the recording; empty means ``topic``.
        rate: Playback speed factor (replay).
        loop: Start again at the end (replay).
        start_delay_s: Wait before the first message (replay) (s).
        wait_for_subscribers: Subscribers to wait for before replaying (0: none).
        wait_timeout_s: Longest wait for them (s); then replay anyway.
        port: Serial port of the reader (m6e).
        baud: First baud rate tried (m6e).
        region: Regulatory region (m6e), e.g. NA, EU, JP.
        power_dbm: Read power (dBm) (m6e).
        antennas: Antenna ports searched, 1-based (m6e, llrp).
        publish_period_s: Reads are published in batches this often (m6e, llrp) (s).
        retry_backoff_s: First wait before reconnecting after an error (m6e, llrp) (s).
        retry_backoff_max_s: Longest wait between reconnection attempts (m6e, llrp) (s).
        host: Address of the LLRP reader, ``HOST`` or ``HOST:PORT`` (llrp).
        llrp_port: LLRP TCP port when ``host`` names none (llrp).
        tx_power_dbm: Transmit power (dBm), nearest in the reader's table; 0: its highest (llrp).
        mode_identifier: Reader mode from its mode table; -1: the reader's default (llrp).
        session: Gen2 session 0..3 (llrp).
        tag_population: Expected tags in view (llrp).
        hop_table_id: Hop table of a hopping reader; 0: the first it lists (llrp).
        channels: Channel indices; empty: hop over the table (llrp, see docs/llrp.md).
        phase_period: Period of the published phase (rad): pi folds the reader's 180-degree
            ambiguity, 2 pi keeps the phase as reported (llrp).
        clock: Read stamps: 'aligned' (reader clock mapped to the host's), 'reader' (its UTC
            as is) or 'host' (receipt time) (llrp).
        keepalive_ms: Keep-alive period asked of the reader; three missed ones count as a lost
            link (llrp) (ms).
        report_every_n_tags: The reader reports every this many reads (llrp).
    """

    source: str = 'm6e'
    topic: str = '/rfid/tag_reads'
    queue_depth: int = 100
    antenna_frame: str = 'rfid_antenna'
    bag: str = ''
    bag_topic: str = ''
    rate: float = 1.0
    loop: bool = False
    start_delay_s: float = 0.0
    wait_for_subscribers: int = 1
    wait_timeout_s: float = 10.0
    port: str = '/dev/ttyUSB0'
    baud: int = 115200
    region: str = 'NA'
    power_dbm: float = 30.0
    antennas: tuple[int, ...] = (1,)
    publish_period_s: float = 0.05
    retry_backoff_s: float = 0.5
    retry_backoff_max_s: float = 10.0
    host: str = ''
    llrp_port: int = 5084
    tx_power_dbm: float = 0.0
    mode_identifier: int = -1
    session: int = 2
    tag_population: int = 4
    hop_table_id: int = 0
    channels: tuple[int, ...] = ()
    phase_period: float = math.pi
    clock: str = 'aligned'
    keepalive_ms: int = 1000
    report_every_n_tags: int = 1

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            msg = f'source {self.source!r} is unknown; use one of {", ".join(SOURCES)}'
            raise ConfigError(msg)
        if self.source == 'replay' and not self.bag:
            msg = 'source replay needs the parameter bag (path of a recording)'
            raise ConfigError(msg)
        if self.source == 'llrp':
            self.llrp_settings()  # checks them
        if self.rate <= 0 or self.publish_period_s <= 0 or self.retry_backoff_s <= 0:
            msg = (f'rate, publish_period_s and retry_backoff_s must be > 0, got {self.rate}, '
                   f'{self.publish_period_s}, {self.retry_backoff_s}')
            raise ConfigError(msg)

    def llrp_settings(self) -> Any:
        """The :class:`~rf_annotate_core.llrp.LlrpSettings` of these parameters."""
        from rf_annotate_core.llrp import LlrpSettings
        from rf_annotate_core.llrp.client import split_address

        if not self.host:
            msg = "source llrp needs the parameter host (the reader's address)"
            raise ConfigError(msg)
        host, port = split_address(self.host, self.llrp_port)
        return LlrpSettings(
            host, port, antennas=self.antennas,
            tx_power_dbm=self.tx_power_dbm if self.tx_power_dbm > 0 else None,
            mode_identifier=self.mode_identifier if self.mode_identifier >= 0 else None,
            session=self.session, tag_population=self.tag_population,
            hop_table_id=self.hop_table_id or None, channels=self.channels,
            phase_period=self.phase_period, clock=self.clock, keepalive_ms=self.keepalive_ms,
            report_every_n_tags=self.report_every_n_tags)


class RfidReader(Node):
    """The node (see module docs)."""

    def __init__(self) -> None:
        super().__init__('rfid_reader')
        from rf_annotate_msgs.msg import TagReadArray

        self.cfg = declare_config(self, ReaderConfig)
        self.factory = cv.rclpy_factory()
        self.drops = DropCounter(self.get_logger())
        self.pub = self.create_publisher(TagReadArray, self.cfg.topic,
                                         qos.internal(self.cfg.queue_depth))
        self.published_msgs = 0
        self.published_reads = 0
        self._stop = threading.Event()
        source: Any
        if self.cfg.source == 'replay':
            source = _Replay(self, Path(self.cfg.bag))
        elif self.cfg.source == 'llrp':
            source = _Llrp(self)
        else:
            source = _M6e(self)
        self._thread = threading.Thread(target=source.run, name=f'rfid-{self.cfg.source}',
                                        daemon=True)
        self._thread.start()

    def publish_reads(self, reads: TagReads, stamp_ns: int, frame_id: str, where: str,
                      total: int) -> None:
        """Publish valid reads; count the ``total - len(reads)`` dropped ones."""
        for _ in range(total - len(reads)):
            self.drops.drop(where, stamp_ns, 'tag read without phase or frequency')
        if len(reads) == 0:
            return
        self.pub.publish(cv.reads_to_tag_read_array(reads, stamp_ns, frame_id, self.factory))
        self.published_msgs += 1
        self.published_reads += len(reads)

    def publish_driver_reads(self, batch: list[Any], where: str) -> None:
        """Publish a batch of a reader driver's reads (M6e or LLRP) in the antenna's frame,
        stamped with the newest; reads without phase or frequency are counted as dropped."""
        reads = TagReads.of_reads(batch)
        valid = reads.select(_valid(reads))
        self.publish_reads(valid, int(reads.stamp_ns[-1]), self.cfg.antenna_frame, where,
                           len(reads))

    def sleep(self, seconds: float) -> bool:
        """Sleep unless the node is closing; True when it is."""
        return self._stop.wait(max(0.0, seconds))

    @property
    def stopping(self) -> bool:
        """Whether the node is closing."""
        return self._stop.is_set()

    def close(self) -> None:
        """Stop the source thread and log the counters."""
        self._stop.set()
        self._thread.join(timeout=3.0)
        self.get_logger().info(f'published {self.published_reads} reads in '
                               f'{self.published_msgs} messages; {self.drops.summary()}')


class _Replay:
    """Tag reads of a recording, republished with their recorded timing.

    The reads are taken out of the bag once, before the replay starts: reading one topic of
    an mcap bag decompresses every chunk, images included, which cost this node more CPU
    during the replay than everything else it does. Tag reads are small (about 0.1 MB per
    minute of recording), so keeping them is cheap.
    """

    def __init__(self, node: RfidReader, bag: Path) -> None:
        from rosbags.highlevel import AnyReader

        from rf_annotate_core.typestore import typestore

        self.node = node
        self.topic = node.cfg.bag_topic or node.cfg.topic
        if not bag.exists():
            msg = f'bag {bag} does not exist; set the parameter bag to a rosbag2 recording'
            raise ConfigError(msg)
        try:
            self.reader = AnyReader([bag], default_typestore=typestore())
            self.reader.open()
        except Exception as err:
            msg = f'{bag}: not a readable rosbag2 recording ({type(err).__name__}: {err})'
            raise BagError(msg) from None
        conns = [c for c in self.reader.connections if c.topic == self.topic]
        if not conns:
            present = ', '.join(sorted({c.topic for c in self.reader.connections}))
            msg = f'{bag}: no topic {self.topic!r} (topics: {present}); set bag_topic'
            raise BagError(msg)
        try:
            self.messages = [(log_ns, conn.msgtype, bytes(raw))
                             for conn, log_ns, raw in self.reader.messages(connections=conns)]
        except Exception as err:
            msg = f'{bag}: reading {self.topic} failed ({type(err).__name__}: {err})'
            raise BagError(msg) from None

    def run(self) -> None:
        try:
            self._run()
        except Exception as err:  # the thread must report, not vanish
            self.node.get_logger().error(f'replay of {self.node.cfg.bag} failed: {err}')

    def _run(self) -> None:
        node, cfg = self.node, self.node.cfg
        self._wait_for_subscribers()
        if node.sleep(cfg.start_delay_s):
            return
        while not node.stopping:
            sent = self._play_once()
            node.get_logger().info(f'replayed {sent} tag read messages of {cfg.bag}')
            if not cfg.loop:
                return

    def _wait_for_subscribers(self) -> None:
        node, cfg = self.node, self.node.cfg
        deadline = time.monotonic() + cfg.wait_timeout_s
        while node.pub.get_subscription_count() < cfg.wait_for_subscribers:
            if time.monotonic() > deadline:
                node.get_logger().warning(
                    f'{cfg.topic}: {node.pub.get_subscription_count()} of '
                    f'{cfg.wait_for_subscribers} subscribers after {cfg.wait_timeout_s} s; '
                    'replaying anyway')
                return
            if node.sleep(0.05):
                return
        node.sleep(MATCH_SETTLE_S)

    def _play_once(self) -> int:
        node = self.node
        start_wall = time.monotonic()
        first: int | None = None
        sent = 0
        for log_ns, msgtype, raw in self.messages:
            first = log_ns if first is None else first
            due = start_wall + (log_ns - first) * 1e-9 / node.cfg.rate
            if node.sleep(due - time.monotonic()):
                break
            msg: Any
            try:
                msg = self.reader.deserialize(raw, msgtype)
                if msgtype != TAG_READ_ARRAY:
                    raise TypeError(f'type {msgtype}')
            except Exception as err:
                node.drops.drop(self.topic, None, f'undecodable message ({err})')
                continue
            reads = cv.tag_read_array_to_reads(msg, self.topic)
            node.publish_reads(reads, cv.stamp_to_ns(msg.header.stamp), str(msg.header.frame_id),
                               self.topic, len(msg.reads))
            sent += 1
        return sent


class _M6e:
    """A serial M6e reader, reconnected with back-off on every error."""

    def __init__(self, node: RfidReader) -> None:
        self.node = node

    def _reader(self) -> Any:
        from rf_annotate_core.m6e.driver import M6eReader

        c = self.node.cfg
        return M6eReader(c.port, baud=c.baud, region=c.region, power_dbm=c.power_dbm,
                         antennas=c.antennas)

    def run(self) -> None:
        node, cfg = self.node, self.node.cfg
        log = node.get_logger()
        backoff = cfg.retry_backoff_s
        while not node.stopping:
            reader = None
            try:
                reader = self._reader()
                version = reader.connect()
                log.info(f'M6e on {cfg.port}: {version.model}, firmware {version.firmware}')
                reader.start()
                backoff = cfg.retry_backoff_s
                self._stream(reader)
            except (RFAnnotateError, OSError) as err:
                log.error(f'M6e on {cfg.port}: {err}; retrying in {backoff:.1f} s')
            finally:
                if reader is not None:
                    self._close(reader)
            if node.sleep(backoff):
                return
            backoff = min(2.0 * backoff, cfg.retry_backoff_max_s)

    def _stream(self, reader: Any) -> None:
        node, cfg = self.node, self.node.cfg
        while not node.stopping:
            batch = list(reader.reads(duration_s=cfg.publish_period_s))
            if batch:
                node.publish_driver_reads(batch, cfg.port)

    def _close(self, reader: Any) -> None:
        try:
            if reader.streaming:
                reader.stop()
        except (RFAnnotateError, OSError) as err:
            self.node.get_logger().warning(f'M6e on {self.node.cfg.port}: stop failed: {err}')
        finally:
            s = reader.stats
            self.node.get_logger().info(
                f'M6e on {self.node.cfg.port}: {s.tags} reads, {s.bad_crc} bad CRC, '
                f'{s.reconnects} reconnects, {s.errors} errors')
            reader.close()


class _Llrp:
    """An LLRP reader, reconnected with back-off after every error (rf_annotate_core.llrp)."""

    def __init__(self, node: RfidReader) -> None:
        self.node = node
        self.settings = node.cfg.llrp_settings()
        self.where = f'LLRP reader at {self.settings.address}'
        self.malformed = 0

    def run(self) -> None:
        from rf_annotate_core.llrp import LlrpReader, stream

        node, cfg = self.node, self.node.cfg
        log = node.get_logger()
        reader = LlrpReader(self.settings)
        try:
            stream(self.settings, node._stop, self._publish, period_s=cfg.publish_period_s,
                   on_connect=self._connected, on_error=self._failed, on_poll=self._count,
                   backoff_s=cfg.retry_backoff_s, backoff_max_s=cfg.retry_backoff_max_s,
                   reader=reader)
        except RFAnnotateError as err:
            log.error(f'{self.where}: {err}; the reader source stops (fix the parameters)')
        except Exception as err:  # the thread must report, not vanish
            log.error(f'{self.where}: stopped by {type(err).__name__}: {err}')
        finally:
            self._count(reader.stats)
            s = reader.stats
            log.info(f'{self.where}: {s.reads} reads in {s.reports} reports, {s.malformed} '
                     f'malformed, {s.connections} connections, {s.silences} silent links, '
                     f'clock offset {s.clock_offset_ns / 1e6:.3f} ms')

    def _connected(self, info: Any) -> None:
        self.node.get_logger().info(f'{self.where}: {info.describe()}, inventorying on '
                                    f'antennas {list(self.settings.antennas)}')

    def _failed(self, err: Exception, wait: float) -> None:
        self.node.get_logger().error(f'{err}; retrying in {wait:.1f} s')

    def _count(self, stats: Any) -> None:
        while self.malformed < stats.malformed:
            self.node.drops.drop(self.where, None, 'malformed report (lengths do not add up)')
            self.malformed += 1

    def _publish(self, batch: list[Any]) -> None:
        self.node.publish_driver_reads(batch, self.where)


def _valid(reads: TagReads) -> Any:
    import numpy as np

    return (np.isfinite(reads.phase) & np.isfinite(reads.phase_period) & (reads.phase_period > 0)
            & (reads.frequency_khz > 0))


def main(args: list[str] | None = None) -> None:
    """Run rfid_reader."""
    run_node(RfidReader, args)


if __name__ == '__main__':
    main()
