"""Studies and sweeps: a study file's grid of configurations times common seeds (:mod:`~experiments.sweeps.study`),
split into shards (:mod:`~experiments.sweeps.sharding`) and run locally or on a Ray cluster
(:mod:`~experiments.sweeps.ray_backend`)."""
