# Parameters of instance_registrar, with their defaults.
# The pipeline parameters it shares with matcher are in pipeline.yaml.
/**:
  ros__parameters:
    # Input RGBDFrame topic.
    frame_topic: /rf_annotate/frame
    # Output FrameInstances topic.
    frame_instances_topic: /rf_annotate/frame_instances
    # Output TrackArray topic (latched).
    tracks_topic: /rf_annotate/tracks
    # std_msgs/Empty: forget the scene and start the next one.
    reset_topic: /rf_annotate/reset
    # Subscription queue of frames; deep, so that a backlog is not lost.
    frame_queue_depth: 300
    # Publisher queue of frame instances.
    output_queue_depth: 300
    # Least time between two TrackArray messages (s).
    tracks_period_s: 0.5
    # Where the tracks' final merges run: ``thread`` or ``process`` (a child process at
    # ``tracks_nice``, off the interpreter lock of the frame callback).
    tracks_worker: thread
    # Niceness added to the tracks' process (0-19).
    tracks_nice: 19
