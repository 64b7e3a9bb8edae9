"""Exports of episodes to other projects' dataset formats (LeRobot v3, UMI's zarr replay buffer)."""
