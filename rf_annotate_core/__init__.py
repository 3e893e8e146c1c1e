"""RF-Annotate core library: the paper's pipeline on numpy arrays. Never imports rclpy."""
