"""The Gymnasium id ``ems/SeriesHEV-v0``, registered without importing our packages first.

Gymnasium 1.x has no plugin entry points, so ``gym.make("ems/SeriesHEV-v0")`` in a fresh interpreter
would not find the id. The install therefore places a one-line ``ems_gym.pth`` in site-packages (see
``setup.py``); Python runs it at start-up, and it executes *this file's source* (embedded at build time),
not ``import envs``: importing our package at every interpreter start would cost time and would take the
name ``envs`` from a user's own folder of that name. What runs at start-up is only :func:`install`: it puts
a one-shot finder on ``sys.meta_path`` that waits for ``gymnasium.envs`` (the module Gymnasium's own
``__init__`` loads to register its built-in envs) and registers our id right after it. No import of
Gymnasium, NumPy or Torch happens until the user imports Gymnasium.

This file imports nothing beyond ``sys``, so it can run standalone; ``envs/__init__`` calls
:func:`register` as well, so an install without the ``.pth`` (a plain source checkout on ``PYTHONPATH``)
behaves as before once ``envs`` is imported.
"""

import sys

GYM_ID = "ems/SeriesHEV-v0"
ENTRY_POINT = "envs.gym_env:SeriesHEVGymEnv"
VECTOR_ENTRY_POINT = "envs.gym_vector:SeriesHEVVectorEnv"


def register(registration=None) -> None:
    """Register ``GYM_ID`` once with Gymnasium's registry (``registration``: the loaded module, if known)."""
    if registration is None:
        from gymnasium.envs import registration
    if GYM_ID not in registration.registry:
        registration.register(id=GYM_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT)


class _AfterGymnasiumEnvs:
    """A one-shot ``sys.meta_path`` finder: lets the normal finders load ``gymnasium.envs``, then registers."""

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium.envs":
            return None
        sys.meta_path.remove(self)
        spec = None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = find(name, path, target) if find is not None else None
            if spec is not None:
                break
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        original = spec.loader.exec_module

        def exec_module(module):
            original(module)
            try:
                register(sys.modules.get("gymnasium.envs.registration"))
            except Exception:  # never break the user's `import gymnasium` over our id
                pass

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    """Arrange for ``GYM_ID`` to be registered whenever Gymnasium is (or has been) imported."""
    if "gymnasium.envs.registration" in sys.modules:
        register(sys.modules["gymnasium.envs.registration"])
    elif not any(isinstance(f, _AfterGymnasiumEnvs) or type(f).__name__ == "_AfterGymnasiumEnvs"
                 for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasiumEnvs())
