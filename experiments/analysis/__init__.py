"""Analysis of results: statistics over seeds (:mod:`~experiments.analysis.stats`), the tabular-against-neural
comparison (:mod:`~experiments.analysis.comparison`), and the one place that builds Markdown tables
(:mod:`~experiments.analysis.tables`) and the one that draws figures (:mod:`~experiments.analysis.plots`)."""
