"""The UnPose node graph: prior, mapping, tracking and backend nodes (thin adapters over unpose_core).

Run one per process with ``python -m unpose_ros.nodes.<name>_node`` or ``unpose node <name>``, all
composed with ``unpose node all``, or the whole graph with ``unpose launch``.
"""
