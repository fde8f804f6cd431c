"""Benchmarks: a table on the console and a JSON file each (bus, synth, recognition, grasp, pipeline, record, boxes, fuzz, soak)."""
