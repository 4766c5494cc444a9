"""Resolve ROS 2 type names (``pkg/msg/Name``) to rclpy message classes."""

from __future__ import annotations

import importlib


def message_class(msgtype: str) -> type:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs.msg.Image``; ValueError if not importable."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        msg = f"not a ROS 2 message type name: {msgtype!r}"
        raise ValueError(msg)
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])  # type: ignore[no-any-return]
    except (ImportError, AttributeError):
        msg = f"message type {msgtype!r} is not installed in this environment"
        raise ValueError(msg) from None
