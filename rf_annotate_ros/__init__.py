"""Thin rclpy nodes of RF-Annotate."""
