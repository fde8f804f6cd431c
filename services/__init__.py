"""Pomona services: one package per pipeline stage plus the shared runtime."""
