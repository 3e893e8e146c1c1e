# Parameters of camera_pose_bridge, with their defaults.
# Topic names follow the input contract (docs/design.md).
/**:
  ros__parameters:
    # Colour image (rgb8 or bgr8).
    color_topic: /camera/camera/color/image_raw
    # Depth aligned to colour (16UC1 mm or 32FC1 m).
    depth_topic: /camera/camera/aligned_depth_to_color/image_raw
    # CameraInfo of the aligned images.
    camera_info_topic: /camera/camera/aligned_depth_to_color/camera_info
    # Tracker pose in the world frame.
    pose_topic: /camera/odom/sample
    # 'odometry' (nav_msgs/Odometry) or 'pose_stamped' (geometry_msgs/PoseStamped).
    pose_type: odometry
    # Static transforms (transient local).
    tf_static_topic: /tf_static
    # Tag reads, only read to learn the antenna frame from header.frame_id.
    tag_reads_topic: /rfid/tag_reads
    # Output RGBDFrame topic.
    frame_topic: /rf_annotate/frame
    # Frame of the pose; empty uses Odometry's child_frame_id.
    tracker_frame: ''
    # Antenna frame; empty learns it from the tag reads' header.frame_id.
    antenna_frame: ''
    # Largest stamp difference of colour, depth and camera_info (ms).
    sync_tolerance_ms: 20.0
    # Unpaired messages kept per stream.
    sync_queue_size: 30
    # Largest gap between two poses interpolated across (ms).
    max_pose_gap_ms: 200.0
    # Poses kept behind the newest one (s).
    pose_buffer_s: 30.0
    # Paired frames waiting for a pose or /tf_static; older are dropped.
    max_pending_frames: 90
    # 'reliable' or 'best_effort', as the camera driver publishes.
    sensor_reliability: reliable
    # Subscription queue of the image and camera_info topics.
    sensor_queue_depth: 30
    # Subscription queue of the pose topic.
    pose_queue_depth: 400
    # Publisher queue of the frame topic.
    frame_queue_depth: 300
