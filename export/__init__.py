"""The export stage: episodes (MCAP v1 + labels) to dataset formats other trainers load.

- :mod:`export.cli`: ``umi export lerobot`` (and ``umi export umi-zarr``).
- :mod:`export.lerobot`: the LeRobot v3.0 writer (``schemas/export_lerobot_v3.md``).
- :mod:`export.umi_zarr`: UMI's zarr replay buffer, ``dataset.zarr.zip`` (``schemas/export_umi_zarr.md``).
- :mod:`export.frames`: per-frame episode data every exporter shares: both arms' TCP pose
  (position, sign-continuous x y z w quaternion) and gripper width, validity, exposure times, the
  task text per frame from the labels, the raw H.264 packets.
- episodes are found and filtered by :mod:`schemas.episode_inputs` (as ``umi shard`` does).
- :mod:`export.stats`: statistics in LeRobot's layout (vectors, per-channel image stats).
- :mod:`export.video`: MP4 files of many episodes, H.264 passed through or encoded.

Like every stage it imports :mod:`schemas` only, never another stage.
"""
