"""Camera ingest: reads RGB-D frames from a source and publishes ``Frame`` messages.

Sources (``source`` in the config): ``synthetic`` (the orchard generator, default), ``folder`` (replay of
colour + 16-bit depth PNG pairs with an intrinsics file), ``realsense`` (Intel RealSense via the optional
``pyrealsense2``, depth aligned to colour), ``mcap`` (the frames of a ``pomona record`` file, re-processed
with today's models). Output: ``frame`` dispatched to one live recognition worker.
"""
