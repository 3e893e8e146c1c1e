# Parameters of rfid_reader, with their defaults.
# source m6e reads a ThingMagic Mercury6e on port; source replay needs bag.
/**:
  ros__parameters:
    # 'm6e' (serial reader) or 'replay' (tag reads of a recording).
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
    # Antenna ports searched, 1-based (m6e).
    antennas: [1]
    # Reads are published in batches this often (m6e) (s).
    publish_period_s: 0.05
    # First wait before reconnecting after an error (m6e) (s).
    retry_backoff_s: 0.5
    # Longest wait between reconnection attempts (m6e) (s).
    retry_backoff_max_s: 10.0
