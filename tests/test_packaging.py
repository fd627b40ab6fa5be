"""The package metadata: what an install reads."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_license_is_an_spdx_string_with_its_file():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    # a TOML table here is deprecated by setuptools and warns on every install
    assert meta["project"]["license"] == "MIT"
    assert any(r.startswith("setuptools>=") and int(r.split(">=")[1].split(".")[0]) >= 77
               for r in meta["build-system"]["requires"])
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


def _fresh_python(code: str, cwd: Path) -> str:
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_gym_make_works_in_a_fresh_interpreter_without_importing_our_packages(tmp_path):
    # the install's ems_gym.pth registers the id when Gymnasium loads; a folder with no `envs` of its own
    out = _fresh_python("import gymnasium as gym\n"
                        "env = gym.make('ems/SeriesHEV-v0')\n"
                        "obs, _ = env.reset(seed=0)\n"
                        "print(type(env.unwrapped).__name__, float(obs[1]))", tmp_path)
    assert out == "SeriesHEVGymEnv 0.5"


def test_the_start_up_hook_imports_nothing_heavy(tmp_path):
    # the .pth runs in every interpreter of the environment: it must not load our packages or Gymnasium
    out = _fresh_python("import sys\n"
                        "print(sorted(m for m in ('envs', 'ems', 'gymnasium', 'numpy', 'torch') if m in sys.modules))",
                        tmp_path)
    assert out == "[]"


def test_the_hook_registers_when_gymnasium_is_already_loaded(tmp_path):
    # envs/__init__ and a late install() both go through the same idempotent register()
    out = _fresh_python("import gymnasium as gym\n"
                        "gym.registry.pop('ems/SeriesHEV-v0', None)\n"
                        "from envs import gym_registration\n"
                        "gym_registration.install(); gym_registration.install()\n"
                        "print(gym.spec('ems/SeriesHEV-v0').vector_entry_point)", tmp_path)
    assert out == "envs.gym_vector:SeriesHEVVectorEnv"
