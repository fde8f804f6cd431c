"""``pomona eval recognition``: Dasnet's figures on labelled photos and synthetic frames, their scoring, reports, pictures and look-alikes."""
