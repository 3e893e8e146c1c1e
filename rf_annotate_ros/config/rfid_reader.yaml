# Parameters of rfid_reader, with their defaults.
# source m6e reads a ThingMagic Mercury6e on port; source llrp an LLRP (Impinj) reader at
# host; source replay needs bag.
/**:
  ros__parameters:
    # 'm6e' (serial reader), 'llrp' (network reader) or 'replay' (tag reads of a recording).
    source: m6e
    # Output topic.
    topic: /rfid/tag_reads
    # Publisher queue (reliable).
    queue_depth: 100
    # header.frame_id of published reads (m6e; replay keeps the recorded one).
    antenna_frame: rfid_antenna
    # Recording to replay (rosbag2 directory or file).
    bag: ''
    # Topic of the tag reads in the recording; empty means ``topic``.
    bag_topic: ''
    # Playback speed factor (replay).
    rate: 1.0
    # Start again at the end (replay).
    loop: false
    # Wait before the first message (replay) (s).
    start_delay_s: 0.0
    # Subscribers to wait for before replaying (0: none).
    wait_for_subscribers: 1
    # Longest wait for them (s); then replay anyway.
    wait_timeout_s: 10.0
    # Serial port of the reader (m6e).
    port: /dev/ttyUSB0
    # First baud rate tried (m6e).
    baud: 115200
    # Regulatory region (m6e), e.g. NA, EU, JP.
    region: NA
    # Read power (dBm) (m6e).
    power_dbm: 30.0
    # Antenna ports searched, 1-based (m6e, llrp).
    antennas: [1]
    # Reads are published in batches this often (m6e, llrp) (s).
    publish_period_s: 0.05
    # First wait before reconnecting after an error (m6e, llrp) (s).
    retry_backoff_s: 0.5
    # Longest wait between reconnection attempts (m6e, llrp) (s).
    retry_backoff_max_s: 10.0
    # Address of the LLRP reader, ``HOST`` or ``HOST:PORT`` (llrp).
    host: ''
    # LLRP TCP port when ``host`` names none (llrp).
    llrp_port: 5084
    # Transmit power (dBm), nearest in the reader's table; 0: its highest (llrp).
    tx_power_dbm: 0.0
    # Reader mode from its mode table; -1: the reader's default (llrp).
    mode_identifier: -1
    # Gen2 session 0..3 (llrp).
    session: 2
    # Expected tags in view (llrp).
    tag_population: 4
    # Hop table of a hopping reader; 0: the first it lists (llrp).
    hop_table_id: 0
    # Channel indices; empty: hop over the table (llrp, see docs/llrp.md).
    channels: []
    # Period of the published phase (rad): pi folds the reader's 180-degree ambiguity, 2 pi
    # keeps the phase as reported (llrp).
    phase_period: 3.141592653589793
    # Read stamps: 'aligned' (reader clock mapped to the host's), 'reader' (its UTC as is) or
    # 'host' (receipt time) (llrp).
    clock: aligned
    # Keep-alive period asked of the reader; three missed ones count as a lost link (llrp) (ms).
    keepalive_ms: 1000
    # The reader reports every this many reads (llrp).
    report_every_n_tags: 1
