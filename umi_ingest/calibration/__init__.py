"""``umi calibrate``: tracker-to-camera and tracker-to-TCP extrinsics from a calibration recording.

- :mod:`~umi_ingest.calibration.calibrate`: the whole calibration, checked on held-out windows.
- :mod:`~umi_ingest.calibration.still`: still windows of a tracker and its pose over each.
- :mod:`~umi_ingest.calibration.board`: the ChArUco board's pose in the wrist-camera frames.
- :mod:`~umi_ingest.calibration.handeye`: eye-in-hand calibration (tracker -> camera).
- :mod:`~umi_ingest.calibration.pivot`: pivot calibration (tracker -> TCP).
"""
