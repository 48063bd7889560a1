"""The study analysis behind ``wand-teleop report``.

- :mod:`app.analysis.data`: read a study database (schema version 1) one trial at a time.
- :mod:`app.analysis.metrics`: pure per-target metrics and normalised profiles over arrays.
- :mod:`app.analysis.stats`: questionnaire statistics (Shapiro-Wilk, paired Wilcoxon).
- :mod:`app.analysis.figures`: the matplotlib (Agg) figures.
- :mod:`app.analysis.report`: the subcommand: stream, reduce, aggregate, write HTML/PNG/CSV.
- :mod:`app.analysis.synthetic`: synthetic studies with known answers (tests, benchmark).
"""
