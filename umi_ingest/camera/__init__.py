"""The wrist cameras: one decode of each video gives everything ingest measures on images.

- :mod:`~umi_ingest.camera.one_pass`: the chain of stages over one camera's decoded frames.
- :mod:`~umi_ingest.camera.image_stats`: per-frame sharpness, exposure and frozen-frame statistics.
- :mod:`~umi_ingest.camera.pyramid`: power-of-two downscaling.
- :mod:`~umi_ingest.camera.video`: H.264 passed through as Annex B, decoded from the same packets.
"""
