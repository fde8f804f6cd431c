"""``pomona eval harvest``: the closed loop on simulated trees, its bus log, scoring, yield count, tracker metrics, report and picture."""
