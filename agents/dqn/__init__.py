"""The DQN learners, in one package: the general TorchRL pipeline and the fused Numba engine that twins it.

* :mod:`agents.dqn.settings`: :class:`~agents.dqn.settings.DQNSettings`, the hyperparameters (imported by the
  configuration without TorchRL, so nothing here is imported by this package on its own);
* :mod:`agents.dqn.network`: the Q-network, TorchRL's MLP of :class:`~agents.dqn.network.StackedLinear` layers;
* :mod:`agents.dqn.replay`: :class:`~agents.dqn.replay.RunSampler`, each run's minibatches from its own seed;
* :mod:`agents.dqn.learners`: :class:`~agents.dqn.learners.DQNLearners`, acting and the gradient step
  (:meth:`~agents.dqn.learners.DQNLearners.gradient_step`), the general pipeline;
* :mod:`agents.dqn.checkpoint`: the learners' optimizer state as flat tensors for checkpoints;
* :mod:`agents.dqn.kernel`: the fused Numba kernel, its numeric twins in :data:`agents.dqn.kernel.TWINS`;
* :mod:`agents.dqn.engine`: the kernel's arrays packed from and unpacked into the learners, episodes run.
"""
