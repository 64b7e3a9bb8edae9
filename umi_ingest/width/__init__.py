"""Gripper width per camera frame, from the two ArUco finger tags or from an encoder log.

- :mod:`~umi_ingest.width.measure`: finger tags detected, then followed, calibrated to metres.
- :mod:`~umi_ingest.width.corners`: sub-pixel marker corners from the markers' outer edges.
- :mod:`~umi_ingest.width.pattern`: is a fitted quadrilateral the marker it should be?
"""
