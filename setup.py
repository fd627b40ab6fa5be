"""Packaging metadata lives in pyproject.toml; this file only adds ``ems_gym.pth`` to the install.

The ``.pth`` line runs ``envs/gym_registration.py``'s source (embedded here at build time) at interpreter
start-up, so that ``gym.make("ems/SeriesHEV-v0")`` works without importing our packages first; see that
module's docstring for why it embeds the source instead of importing ``envs``.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.editable_wheel import editable_wheel

PTH_NAME = "ems_gym.pth"
HOOK_SOURCE = Path(__file__).parent / "envs" / "gym_registration.py"


def pth_line() -> str:
    code = HOOK_SOURCE.read_text(encoding="utf-8") + "\ninstall()\n"
    return f"import sys; exec(compile({ascii(code)}, {str(HOOK_SOURCE.name)!r}, 'exec'), {{'__name__': 'ems_gym_pth'}})\n"


class BuildPyWithPth(build_py):
    """``build_py`` that also writes ``ems_gym.pth`` at the root of the build (site-packages once installed)."""

    def run(self):
        super().run()
        target = Path(self.build_lib) / PTH_NAME
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(pth_line(), encoding="utf-8")

    def get_outputs(self, include_bytecode=True):
        return [*super().get_outputs(include_bytecode), str(Path(self.build_lib) / PTH_NAME)]

    def get_output_mapping(self):
        mapping = dict(super().get_output_mapping())
        mapping[str(Path(self.build_lib) / PTH_NAME)] = str(HOOK_SOURCE)
        return mapping


class _StrategyWithPth:
    """Wraps setuptools' editable strategy so that the editable wheel carries ``ems_gym.pth`` too."""

    def __init__(self, strategy):
        self.strategy = strategy

    def __enter__(self):
        self.strategy.__enter__()
        return self

    def __exit__(self, *exc):
        return self.strategy.__exit__(*exc)

    def __call__(self, wheel, files, mapping):
        self.strategy(wheel, files, mapping)
        wheel.writestr(PTH_NAME, pth_line().encode("utf-8"))


class EditableWheelWithPth(editable_wheel):
    """``pip install -e``: setuptools' editable wheel never copies build outputs, so add the ``.pth`` here.

    ``_select_strategy`` is setuptools' own hook (stable since setuptools 64); if a future setuptools drops
    it, the install still works and ``gym.make`` needs ``import envs`` first, as it did before.
    """

    def _select_strategy(self, *args, **kwargs):
        return _StrategyWithPth(super()._select_strategy(*args, **kwargs))


commands = {"build_py": BuildPyWithPth}
if hasattr(editable_wheel, "_select_strategy"):
    commands["editable_wheel"] = EditableWheelWithPth
setup(cmdclass=commands)
