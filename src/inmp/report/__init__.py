"""Reporting: run and sweep outputs -> the paper's tables and figures (for the notebooks).

- ``inmp.report.results``: run / sweep dirs -> runs and failures DataFrames; the command line
  ``python -m inmp.report.results DIR [DIR ...] --table N``,
- ``inmp.report.tables``: the paper's Tables 1-4 (and ours: 2b, planning) from those runs, with
  the intervals of ``inmp.report.stats``,
- ``inmp.report.figures``: matplotlib Figures and RGB arrays of samples, plans, episodes and
  table columns,
- ``inmp.report.paired``: two closed-loop evaluation records paired episode by episode
  (``python -m inmp.report.paired A.json B.json``),
- ``inmp.report.notebook``: the checkpoints, modules, batches and videos of a results dir that
  the qualitative notebook draws.

Nothing is imported here: each module pulls in only what it needs (pandas for the tables, torch
and matplotlib for the figures).
"""
