"""The paper's experiments: the reproduction of E1-E6 (:mod:`~experiments.paper.reproduce`), E7 beyond the paper
(:mod:`~experiments.paper.e7`), the report (:mod:`~experiments.paper.report`) and the study files
(:mod:`~experiments.paper.studies`)."""
