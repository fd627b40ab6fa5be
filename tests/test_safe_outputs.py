"""Outputs that never destroy what they do not own (issue 28): user-named files (``--trace``, ``--plot``,
``export --out``) are written through a symlink or refused, never over a device, a folder, an input, another
output or an existing file without ``--overwrite``; a resume is refused on a missing folder or changed inputs;
exported C names always compile."""

import hashlib
import os
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch
from conftest import write_cycle_slice, write_small_study
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments.cli import main

EMS = str(Path(sys.executable).with_name("ems"))
CC = shutil.which("cc")
SIM = ["simulate", "--controller", "constant:0"]


def snapshot(root: Path) -> dict:
    """Every entry under ``root``: its kind, a link's target, a file's content hash; plus /dev/null's node."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            info = os.lstat(p)
            if stat.S_ISLNK(info.st_mode):
                out[str(p.relative_to(root))] = ("link", os.readlink(p))
            elif stat.S_ISREG(info.st_mode):
                out[str(p.relative_to(root))] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
            else:
                out[str(p.relative_to(root))] = ("dir" if stat.S_ISDIR(info.st_mode) else "other", None)
    null = os.lstat("/dev/null")
    out["/dev/null"] = (null.st_mode, null.st_rdev, null.st_ino)
    return out


def _one_error_line(capsys, *words):
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    return write_cycle_slice(tmp_path_factory.mktemp("cycle"), 60)


def test_a_symlink_target_is_written_through_and_stays_a_link(tmp_path, capsys, cycle):
    real = tmp_path / "real.csv"
    real.write_text("mine\n")
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    assert main([*SIM, "--cycle", cycle, "--trace", str(link)]) == 2  # an existing file: not without --overwrite
    _one_error_line(capsys, str(link), "--overwrite")
    assert real.read_text() == "mine\n"
    assert main([*SIM, "--cycle", cycle, "--trace", str(link), "--overwrite"]) == 0
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text().startswith("time_s,")


def test_a_link_to_the_commands_stdout_is_not_replaced(tmp_path):
    """``ems simulate --trace /dev/stdout > f`` replaced /dev/stdout with a regular file when run as root; the
    same through a private link to /proc/self/fd/1, so that the test never touches /dev."""
    if not os.path.exists("/proc/self/fd/1"):
        pytest.skip("no /proc here")
    link = tmp_path / "stdout"
    link.symlink_to("/proc/self/fd/1")
    with open(tmp_path / "f", "w") as f:
        p = subprocess.run([EMS, *SIM, "--cycle", "tow2", "--trace", str(link)], stdout=f,
                           stderr=subprocess.PIPE, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "stdout" in p.stderr, p.stderr
    assert link.is_symlink() and os.readlink(link) == "/proc/self/fd/1"


def test_an_input_or_a_second_output_is_never_written(tmp_path, capsys, cycle):
    own = tmp_path / "cycle.csv"
    shutil.copy(cycle, own)
    before = own.read_bytes()
    assert main([*SIM, "--cycle", str(own), "--trace", str(own)]) == 2
    _one_error_line(capsys, "input of this command", "--cycle")
    alias = tmp_path / "alias.csv"
    alias.symlink_to(own)
    assert main([*SIM, "--cycle", str(alias), "--trace", str(tmp_path / "." / "cycle.csv"), "--overwrite"]) == 2
    _one_error_line(capsys, "input of this command")
    assert own.read_bytes() == before
    both = tmp_path / "both.png"
    assert main([*SIM, "--cycle", str(own), "--plot", str(both), "--trace", str(both)]) == 2
    _one_error_line(capsys, "--plot output", "own path")
    assert not both.exists()


@pytest.mark.parametrize("command", [["schedules", "--episodes", "3"], ["cycles", "--cycle", "tow2"]])
def test_plots_of_other_commands_need_overwrite_for_an_existing_file(tmp_path, capsys, command):
    png = tmp_path / "fig.png"
    png.write_bytes(b"keep")
    assert main([*command, "--plot", str(png)]) == 2
    _one_error_line(capsys, str(png), "--overwrite")
    assert png.read_bytes() == b"keep"
    assert main([*command, "--plot", str(png), "--overwrite"]) == 0
    assert png.read_bytes().startswith(b"\x89PNG")


KINDS = ["new", "regular", "link", "link_chain", "dangling", "devnull", "link_devnull", "folder", "link_folder",
         "input", "link_input", "other_output"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), overwrite=st.booleans())
def test_property_nothing_outside_the_commands_own_new_files_changes(cycle, kind, overwrite):
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "data.csv").write_text("someone's data\n")
        (root / "folder").mkdir()
        cyc = root / "cycle.csv"
        shutil.copy(cycle, cyc)
        target = root / "target.csv"
        plot = []
        if kind == "regular":
            target.write_text("someone's file\n")
        elif kind == "link":
            target.symlink_to(root / "data.csv")
        elif kind == "link_chain":
            (root / "hop.csv").symlink_to("data.csv")
            target.symlink_to("hop.csv")
        elif kind == "dangling":
            target.symlink_to(root / "missing" / "x.csv")
        elif kind == "devnull":
            target = Path("/dev/null")
        elif kind == "link_devnull":
            target.symlink_to("/dev/null")
        elif kind == "folder":
            target = root / "folder"
        elif kind == "link_folder":
            target.symlink_to("folder")
        elif kind == "input":
            target = cyc
        elif kind == "link_input":
            target.symlink_to(cyc)
        elif kind == "other_output":
            plot = ["--plot", str(target)]
        before = snapshot(root)
        rc = main([*SIM, "--cycle", str(cyc), *plot, "--trace", str(target)] + (["--overwrite"] if overwrite else []))
        after = snapshot(root)
        allowed = kind == "new" or (overwrite and kind in ("regular", "link", "link_chain"))
        assert rc == (0 if allowed else 2), (kind, overwrite)
        if not allowed:
            assert after == before, kind
            return
        written = {"new": "target.csv", "regular": "target.csv"}.get(kind, "data.csv")
        changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
        assert changed == {written}, (kind, changed)
        assert after[written][0] == "file" and (root / written).read_text().startswith("time_s,")


def test_resume_of_a_folder_that_does_not_exist_is_refused(tmp_path, capsys, cycle):
    out = tmp_path / "typo"
    assert main(["train", "--episodes", "1", "--cycle", cycle, "--out", str(out), "--resume", "--quiet",
                 "--no-tensorboard"]) == 2
    _one_error_line(capsys, str(out), "--resume")
    assert not out.exists()


def test_a_sweep_resume_of_a_folder_that_does_not_exist_is_refused(tmp_path, capsys):
    study = write_small_study(tmp_path, "typo", seconds=60, episodes=1, seeds=1)
    out = tmp_path / "typo"
    assert main(["sweep", "--config", str(study), "--out", str(out), "--resume", "--quiet"]) == 2
    _one_error_line(capsys, str(out), "--resume")
    assert not out.exists()


@pytest.fixture(scope="module")
def trained(tmp_path_factory, cycle):
    """A one-episode tabular run on its own copy of the cycle."""
    folder = tmp_path_factory.mktemp("trained")
    own = folder / "cycle.csv"
    shutil.copy(cycle, own)
    args = ["train", "--episodes", "1", "--runs", "2", "--cycle", str(own), "--quiet", "--no-tensorboard",
            "--engine", "general"]
    assert main([*args, "--out", str(folder / "run")]) == 0
    return folder, args


def _copy_run(trained, dst: Path) -> Path:
    folder, _ = trained
    shutil.copytree(folder / "run", dst)
    return dst


def test_a_resume_after_the_cycle_changed_is_refused_naming_it(trained, tmp_path, capsys):
    folder, args = trained
    run = _copy_run(trained, tmp_path / "run")
    cyc = folder / "cycle.csv"
    assert main([*args, "--out", str(run), "--resume"]) == 0  # unchanged: resumes (nothing left to train)
    capsys.readouterr()
    original = cyc.read_bytes()
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
    try:
        lines = original.decode().splitlines(keepends=True)
        t, p = lines[5].strip().split(",")
        lines[5] = f"{t},{float(p) + 1.0:.3f}\n"
        cyc.write_text("".join(lines))
        assert main([*args, "--out", str(run), "--resume"]) == 2
        _one_error_line(capsys, str(cyc), "changed since", "checkpoint.pt")
    finally:
        cyc.write_bytes(original)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"} == before


def test_a_resume_after_the_config_file_changed_is_refused(tmp_path, capsys, cycle):
    config = tmp_path / "c.toml"
    config.write_text(f'episodes = 1\ncycle = "{cycle}"\n')
    args = ["train", "--config", str(config), "--quiet", "--no-tensorboard", "--engine", "general", "--out",
            str(tmp_path / "run")]
    assert main(args) == 0
    config.write_text(f'# tuned\nepisodes = 1\ncycle = "{cycle}"\n')
    capsys.readouterr()
    assert main([*args, "--resume"]) == 2
    _one_error_line(capsys, str(config), "config file changed")


def test_an_older_checkpoint_without_hashes_still_resumes(trained, tmp_path, capsys):
    _, args = trained
    run = _copy_run(trained, tmp_path / "old")
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert [v["what"] for v in state["inputs"].values()] == ["cycle file"]
    del state["inputs"]
    torch.save(state, run / "checkpoint.pt")
    assert main([*args, "--out", str(run), "--resume"]) == 0


def test_export_never_overwrites_its_policy_and_needs_overwrite_for_its_own_earlier_files(trained, tmp_path, capsys):
    folder, _ = trained
    run = _copy_run(trained, tmp_path / "run")
    policy = run / "policy.pt"
    before = policy.read_bytes()
    assert main(["export", str(policy), "--format", "csv", "--out", str(policy)]) == 2
    _one_error_line(capsys, str(policy), "input of this command")
    assert policy.read_bytes() == before
    out = tmp_path / "c"
    out.mkdir()
    assert main(["export", str(run), "--format", "c", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["export", str(run), "--format", "c", "--out", str(out)]) == 2
    _one_error_line(capsys, "policy.h", "--overwrite")
    (out / "policy.h").unlink()
    (out / "policy_example.c").write_text("/* my edits */\n")
    assert main(["export", str(run), "--format", "c", "--out", str(out)]) == 2  # the example too is checked
    _one_error_line(capsys, "policy_example.c", "--overwrite")
    assert (out / "policy_example.c").read_text() == "/* my edits */\n" and not (out / "policy.h").exists()
    assert main(["export", str(run), "--format", "c", "--out", str(out), "--overwrite"]) == 0
    assert "#include \"policy.h\"" in (out / "policy_example.c").read_text()


@pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH")
def test_exported_c_compiles_whatever_the_names(trained, tmp_path, capsys):
    """A policy folder whose path holds ``*/`` (it ended the header's comment) and a header name with spaces,
    a dash and non-ASCII letters (they went into the include guard): the example compiles with -Werror."""
    weird = _copy_run(trained, tmp_path / "x*")
    header = tmp_path / "naïve policy-v2 (é).h"
    assert main(["export", str(weird), "--format", "c", "--out", str(header)]) == 0
    example = tmp_path / "naïve policy-v2 (é)_example.c"
    built = subprocess.run([CC, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-o",
                            str(tmp_path / "ex"), str(example), "-lm"], capture_output=True, text=True)
    assert built.returncode == 0, built.stderr
    guard = header.read_text().split("#ifndef ", 1)[1].split()[0]
    assert guard.isascii() and guard.replace("_", "").isalnum(), guard
    done = subprocess.run([str(tmp_path / "ex")], input="10 0.5\n", capture_output=True, text=True, check=True)
    assert done.stdout.startswith("0 ")


@pytest.mark.parametrize("name", ['say "hi".h', "it's.h", "back\\slash.h", "tri??-graph.h", "new\nline.h"])
def test_a_header_name_that_an_include_cannot_carry_is_refused(trained, tmp_path, capsys, name):
    folder, _ = trained
    assert main(["export", str(folder / "run"), "--format", "c", "--out", str(tmp_path / name)]) == 2
    _one_error_line(capsys, "--out", "#include")
    assert list(tmp_path.iterdir()) == []
