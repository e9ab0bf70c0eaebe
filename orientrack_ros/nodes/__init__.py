"""Thin rclpy nodes.

Message fields are read and written only in :mod:`.conversions`; QoS profiles live in
:mod:`.qos`.
"""
