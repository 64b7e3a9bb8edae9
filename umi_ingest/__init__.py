"""umi_ingest: raw recording sessions -> episode MCAPs, a Parquet catalog and a frame account.

The story of one session (:mod:`umi_ingest.session`), and where each step lives:

- :mod:`~umi_ingest.inputs`: read a raw session folder once, validate and hash it;
  :mod:`~umi_ingest.privacy` pseudonymises collector ids before anything is written;
  :mod:`~umi_ingest.libsurvive` reads libsurvive ``.rec.gz`` recordings as tracker logs.
- :mod:`umi_ingest.camera`: one decode of each camera's video gives everything measured on images
  (finger tags, image statistics, image motion), and H.264 passthrough for the episodes.
- :mod:`umi_ingest.clock`: device clock -> host clock, and the camera-to-tracker offset.
- :mod:`~umi_ingest.frames`: which frames have a trustworthy time and which belong together;
  :mod:`~umi_ingest.episodes`: operator START..STOP spans cut into episodes, every frame accounted.
- :mod:`umi_ingest.fusion`: each tracker's glitchy pose log -> its pose at every frame (Kalman + RTS).
- :mod:`umi_ingest.width`: gripper width from the ArUco finger tags (or an encoder log).
- :mod:`umi_ingest.output`: episode MCAP v1 files and the per-episode QC metrics.
- :mod:`umi_ingest.calibration`: ``umi calibrate``, hand-eye and pivot extrinsics from a recording.
- :mod:`~umi_ingest.run`: many sessions in parallel into one output folder with its catalogs;
  :mod:`~umi_ingest.cli`: ``umi validate``, ``umi ingest`` and ``umi calibrate``.
"""
