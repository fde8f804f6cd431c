"""Shared runtime of every Pomona service: bus, config, metrics, run loop, geometry, fakes for tests.

Nothing heavy is imported here; import the submodule you need.
"""
