"""Pose fusion: one VIVE tracker's irregular, glitchy pose log -> its pose at every camera frame.

Conventions are stated once, in :mod:`umi_ingest.fusion.fuse`, for every module here.

- :mod:`~umi_ingest.fusion.fuse`: :func:`fuse_tracker`, the whole fusion of one tracker.
- :mod:`~umi_ingest.fusion.clean`: raw log rows -> time-sorted samples, trusted or not.
- :mod:`~umi_ingest.fusion.reference`: the world frame from the static reference tracker.
- :mod:`~umi_ingest.fusion.gate`: forward Kalman pass, which samples to believe.
- :mod:`~umi_ingest.fusion.spin`: solver spins (a constant rotation per update), rejected first.
- :mod:`~umi_ingest.fusion.smooth`: backward RTS pass, and the pose at any time inside a track.
- :mod:`~umi_ingest.fusion.support`: what the accepted samples support: the covariance a gap
  implies, and spans the smoother invented (invalid).
- :mod:`~umi_ingest.fusion.chain`, :mod:`~umi_ingest.fusion.orientation`: the kinematic chain and
  the rotation maths both filters share.
- :mod:`~umi_ingest.fusion.extrinsics`: tracker poses -> TCP and camera poses, with covariances.
- :mod:`~umi_ingest.fusion.config`: every setting and rejection code, with where it comes from.
- :mod:`~umi_ingest.fusion.baselines`: interpolation and a plain Kalman filter, for the benchmark.
"""
