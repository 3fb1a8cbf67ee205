"""The parts of `mjx-shm reproduce` (mjx_shm/plot/reproduce.py, which writes the document):
the gain/coherence spectra (`spectra`), the variants and their simulation jobs (`variants`),
the judging functions (`judges`), the thesis's findings and the plausibility table
(`findings`), and the figures (`figures`)."""
