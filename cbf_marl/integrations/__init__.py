"""Faces of the arena for MARL libraries (the ``integrations`` extra).

* :mod:`cbf_marl.integrations.torchrl_env`: :class:`ArenaTorchRLEnv`, a native batched TorchRL
  ``EnvBase`` over ``arena_rl_v0.vector_env`` (batch_size ``[B]``, one ``"agents"`` group, as
  VMAS's TorchRL env has).
* :mod:`cbf_marl.integrations.benchmarl_task`: :class:`ArenaTask`, a BenchMARL task over it
  (with and without a shield).

Nothing in the core package imports these modules (torch stays out of the core install);
docs/baselines.md shows them in use.
"""
