"""``pomona monitor``: one live web page of the running pipeline (no build step, 127.0.0.1:8080).

It subscribes to the bus like any observer: the latest colour frame with masks, boxes, sphere outlines and
grasp arrows; capture-to-pose latency over the last minute against the budget, per-stage times; frames/s;
drops by stage and reason; live instances per stage. Frames are kept as bytes and only the newest one is
decoded and drawn, when a browser asks: a slow page skips frames, the pipeline never waits for it.
"""
