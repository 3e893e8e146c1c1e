# Parameters of matcher, with their defaults.
# The pipeline parameters it shares with instance_registrar are in pipeline.yaml.
/**:
  ros__parameters:
    # Input TagReadArray topic.
    tag_reads_topic: /rfid/tag_reads
    # Input FrameInstances topic.
    frame_instances_topic: /rf_annotate/frame_instances
    # Input TrackArray topic (latched).
    tracks_topic: /rf_annotate/tracks
    # RGBDFrame topic, read for the overlay's colour image (subscribed only while the overlay
    # has subscribers).
    frame_topic: /rf_annotate/frame
    # Output 16UC1 EPC labels per pixel (colour header, 0 = none).
    labelled_mask_topic: /rf_annotate/labelled_mask
    # Output labelled objects of each mask.
    labelled_instances_topic: /rf_annotate/labelled_instances
    # Output rgb8 picture for people.
    overlay_topic: /rf_annotate/overlay
    # Output tag -> track assignments (latched).
    assignments_topic: /rf_annotate/assignments
    # Published (std_msgs/Empty) when a finalise asks for a reset.
    reset_topic: /rf_annotate/reset
    # Service rf_annotate_msgs/srv/Finalize.
    finalize_service: /rf_annotate/finalize
    # With ``republish_final``: every frame's final mask.
    final_labelled_mask_topic: /rf_annotate/final/labelled_mask
    # With ``republish_final``: every frame's final objects.
    final_labelled_instances_topic: /rf_annotate/final/labelled_instances
    # Re-solve the matching after this many new frames (30: every 2 s at 15 Hz). A live solve
    # costs a few hundred ms of CPU, growing with the scene; solving more often makes the live
    # masks follow the evidence sooner but competes with the segmentation for the cores (at 10
    # the graph fell behind 15 Hz on 2 cores).
    solve_every_frames: 30
    # Finalise when no frame arrived for this long (s); 0: never.
    finalize_after_idle_s: 3.0
    # On finalising, publish every frame's mask again with the final assignments (what ``rf-
    # annotate annotate`` writes).
    republish_final: false
    # Publish the overlay picture (drawn only while it has subscribers).
    publish_overlay: true
    # JSON/YAML file {EPC or EPC prefix: class name}; empty: EPCs are classes.
    label_map: ''
    # Where live solves run: ``thread`` or ``process`` (a child process at
    # ``live_solve_nice``, off the interpreter lock of the callbacks: for a robot with a core
    # to spare; see docs/ros.md).
    live_solve_worker: thread
    # Niceness added to the live solves' process (0-19).
    live_solve_nice: 19
    # Subscription queues (reliable).
    queue_depth: 300
    # Publisher queues of the per-frame outputs.
    output_queue_depth: 300
