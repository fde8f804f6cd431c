"""Starts the whole pipeline on one machine (``pomona up``) and measures it (``pomona bench pipeline``)."""
