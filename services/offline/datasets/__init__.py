"""Data sets: readers for the real photo sets and their split, the synthetic RGB-D set and its pictures."""
