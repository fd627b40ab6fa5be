"""``ems sweep --backend ray``: a Ray head and one worker node on 127.0.0.1 give the local backend's results.

Every Ray process here is bound to 127.0.0.1, runs without dashboard or usage statistics, holds this test's
own authentication token, and lives in a process group of its own, which the finalizer kills.
"""

import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import same_data, write_small_study
from experiments.cli import main
from experiments.sweeps.sharding import plan_shards, run_key
from experiments.sweeps.study import load_study, run_study, write_sweep_outputs

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="ray is not installed (pip install -e '.[ray]')")

# `ray start` replaces a loopback --node-ip-address with the machine's network address on Linux, and will not
# start a worker node when told to keep loopback addresses (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, which the head
# and the driver use). This launcher runs `ray start` with Ray's own address lookup pinned to 127.0.0.1 and
# hands the loopback setting to the node's processes.
_WORKER_NODE = (
    "import os, sys\n"
    "import ray._private.services as services\n"
    "from ray.scripts.scripts import main\n"
    "services.get_node_ip_address = lambda address=None: '127.0.0.1'\n"
    "os.environ['RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER'] = '0'\n"
    "sys.exit(main())\n"
)


def _free_port() -> int:
    while True:  # outside Ray's default worker port range (10002-19999)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port > 20000:
            return port


def _study_file(folder: Path) -> Path:
    return write_small_study(folder, "on_ray", seconds=300, episodes=4)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    return _study_file(tmp_path_factory.mktemp("study"))


@pytest.fixture(scope="module")
def reference(study, tmp_path_factory):
    """The local backend on the same seeds (fused kernel; the general pipeline gives the same numbers)."""
    out = tmp_path_factory.mktemp("local") / "study"
    s = load_study(study)
    results = run_study(s, out, progress=False)
    write_sweep_outputs(s, results, out)
    return out, results


class _Node:
    """``ray start`` in a process group of its own; everything it starts stays in that group."""

    def __init__(self, argv: list[str], env: dict, log: Path):
        self.log = log
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(argv, env=env, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         start_new_session=True)
        try:
            rc = self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            rc = None
        if rc != 0:
            self.kill()
            raise RuntimeError(f"ray start failed ({rc}):\n{log.read_text()[-3000:]}")

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A head (no CPUs: it only schedules) and one worker node with 2 CPUs, all on 127.0.0.1."""
    from experiments.sweeps.ray_backend import ray_session

    logs = tmp_path_factory.mktemp("ray_logs")
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's unix socket paths must stay < 107 chars
    port = _free_port()
    token = secrets.token_hex(32)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
           "RAY_AUTH_TOKEN": token}
    common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats", "--include-log-monitor=false",
              "--object-store-memory", str(100 * 2**20)]
    ray_cli = str(Path(sys.executable).with_name("ray"))
    nodes = []
    mp = pytest.MonkeyPatch()
    try:
        nodes.append(_Node([ray_cli, "start", "--head", "--port", str(port), "--num-cpus", "0",
                            "--include-dashboard=false", "--ray-client-server-port", str(_free_port()),
                            "--temp-dir", temp_dir, *common], env, logs / "head.log"))
        nodes.append(_Node([sys.executable, "-c", _WORKER_NODE, "start", "--address", f"127.0.0.1:{port}",
                            "--num-cpus", "2", *common], {**env, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1"},
                           logs / "worker.log"))
        mp.setenv("RAY_AUTH_TOKEN", token)
        address = f"127.0.0.1:{port}"
        # one driver connection for the module: its worker processes stay warm from one test to the next
        with ray_session(address) as ray:
            nodes_seen = [n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]]
            assert nodes_seen == ["127.0.0.1", "127.0.0.1"], nodes_seen
            yield SimpleNamespace(address=address, groups={n.proc.pid for n in nodes})
    finally:
        mp.undo()
        for node in reversed(nodes):
            node.kill()
        shutil.rmtree(temp_dir, ignore_errors=True)


def _assert_same_results(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.config == rb.config and ra.seeds == rb.seeds
        assert set(ra.history) == set(rb.history)
        for k in ra.history:
            assert np.array_equal(ra.history[k], rb.history[k]), k
        assert np.array_equal(ra.theta, rb.theta)
        assert ra.greedy == rb.greedy
        assert torch.equal(ra.q, rb.q)


def _assert_same_outputs(ref: Path, out: Path):
    from tbparse import SummaryReader

    a = json.loads((ref / "results.json").read_text())
    b = json.loads((out / "results.json").read_text())
    a.pop("environment"), b.pop("environment")
    assert a == b
    assert (ref / "summary.md").read_text() == (out / "summary.md").read_text()
    batches = sorted(p.name for p in (ref / "batches").iterdir())
    assert batches == sorted(p.name for p in (out / "batches").iterdir())
    for name in batches:
        pa = torch.load(ref / "batches" / name / "policy.pt", weights_only=True)
        pb = torch.load(out / "batches" / name / "policy.pt", weights_only=True)
        assert pa.keys() == pb.keys()
        for k in pa:
            assert same_data(pa[k], pb[k]), k
        ja = json.loads((ref / "batches" / name / "result.json").read_text())
        jb = json.loads((out / "batches" / name / "result.json").read_text())
        assert ja["runs"] == jb["runs"] and ja["config"] == jb["config"]

    def tb(folder):
        r = SummaryReader(str(folder / "tb"), extra_columns={"dir_name"})
        s = r.scalars
        s = s[s["tag"] != "charts/SPS"].sort_values(["dir_name", "tag", "step"]).reset_index(drop=True)
        t = r.text.sort_values(["dir_name", "tag"]).reset_index(drop=True)
        return s, t

    (sa, ta), (sb, tb_) = tb(ref), tb(out)
    assert len(sa) > 0 and sa.equals(sb)
    assert ta.equals(tb_)


def _assert_only_loopback(groups: set[int]) -> None:
    """Every socket of the cluster's processes and of this driver is on 127.0.0.1, listening or connected."""
    import ipaddress

    import psutil

    def loopback(ip: str) -> bool:
        addr = ipaddress.ip_address(ip.split("%")[0])
        return (getattr(addr, "ipv4_mapped", None) or addr).is_loopback

    seen = 0
    for proc in psutil.process_iter():
        try:
            if proc.pid != os.getpid() and os.getpgid(proc.pid) not in groups:
                continue
            conns = proc.net_connections(kind="inet")
        except (psutil.Error, ProcessLookupError):
            continue
        for c in conns:
            seen += 1
            assert loopback(c.laddr.ip) and (not c.raddr or loopback(c.raddr.ip)), (proc.name(), c)
    assert seen > 10  # the check saw the cluster's sockets


def _ledger(out: Path) -> dict:
    return json.loads((out / "shards" / "progress.json").read_text())["shards"]


@needs_ray
def test_an_unreachable_address_is_one_error_line(study, tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    rc = main(["sweep", "--config", str(study), "--out", str(tmp_path / "x"), "--backend", "ray",
               "--address", f"127.0.0.1:{port}", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("error: field '--address': cannot reach a Ray cluster"), err


def test_the_ray_backend_without_ray_installed_is_one_error_line(study, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if it were not installed
    rc = main(["sweep", "--config", str(study), "--out", str(tmp_path / "x"), "--backend", "ray", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip() == "error: field '--backend': the ray backend needs Ray, an optional extra: " \
                                      "pip install -e '.[ray]'"


def test_ray_options_need_the_ray_backend(study, tmp_path, capsys):
    assert main(["sweep", "--config", str(study), "--out", str(tmp_path / "x"), "--shard-runs", "2"]) == 2
    assert "field '--shard-runs': applies to --backend ray only" in capsys.readouterr().err


def test_shards_are_balanced_and_cover_every_run_once(study):
    s = load_study(study).with_budget(n_seeds=3)
    keys = {run_key(c, seed) for c in s.configs for seed in s.seeds}
    for size in (1, 2, 3, 4):
        shards = plan_shards(s, set(), size)
        runs = [run_key(c, seed) for sh in shards for c, seed in zip(sh.configs, sh.seeds)]
        assert sorted(runs) == sorted(keys) and max(sh.n_runs for sh in shards) <= size
        for g in {sh.group for sh in shards}:
            sizes = [sh.n_runs for sh in shards if sh.group == g]
            assert max(sizes) - min(sizes) <= 1
    done = set(list(keys)[:2])
    assert {run_key(c, seed) for sh in plan_shards(s, done, 2) for c, seed in zip(sh.configs, sh.seeds)} == keys - done


@needs_ray
def test_a_study_on_a_ray_cluster_equals_the_local_backend(cluster, study, reference, tmp_path, capsys):
    ref, _ = reference
    out = tmp_path / "ray"
    argv = ["sweep", "--config", str(study), "--out", str(out), "--backend", "ray", "--address", cluster.address,
            "--shard-runs", "2", "--quiet"]
    assert main(argv) == 0, capsys.readouterr().err
    _assert_same_outputs(ref, out)
    ledger = _ledger(out)
    assert len(ledger) == 4 and all(e["done"] and len(e["attempts"]) == 1 for e in ledger.values())
    assert all(e["attempts"][0]["pid"] != os.getpid() for e in ledger.values())  # trained on the workers

    # a resume trains nothing that is finished: here only the runs of the one shard file removed
    files = sorted((out / "shards").glob("*.pt"))
    mtimes = {p: p.stat().st_mtime_ns for p in files}
    files[0].unlink()
    assert main(argv + ["--resume"]) == 0, capsys.readouterr().err
    _assert_same_outputs(ref, out)
    again = _ledger(out)
    assert len(again[files[0].stem]["attempts"]) == 2
    assert all(len(again[p.stem]["attempts"]) == 1 and p.stat().st_mtime_ns == mtimes[p] for p in files[1:])
    assert main(argv) == 2 and "add --resume" in capsys.readouterr().err  # never overwritten without --resume
    # a shard no node can hold is refused at once rather than left waiting
    argv[argv.index("--out") + 1] = str(tmp_path / "gpu")
    assert main(argv + ["--gpus-per-shard", "1"]) == 2
    assert "field '--gpus-per-shard': no node of the cluster can hold a shard" in capsys.readouterr().err


@needs_ray
def test_a_worker_killed_mid_study_still_gives_the_complete_identical_result(cluster, study, reference, tmp_path):
    """SIGKILL the worker process of a running shard once another shard has finished: Ray retries the killed
    shard on a new worker, the finished one is not run again, and the result equals the local backend's."""
    from experiments.sweeps.ray_backend import run_study_ray

    ref, ref_results = reference
    out = tmp_path / "ray"
    killed: list[tuple[str, int]] = []
    stop = threading.Event()

    def killer():
        # SIGSTOP first, then check the shard is still unfinished: a stopped worker cannot finish it meanwhile
        while not stop.is_set() and not killed:
            time.sleep(0.05)
            try:
                ledger = _ledger(out)
            except (OSError, ValueError):
                continue
            if not any(e["done"] for e in ledger.values()):
                continue
            running = [(e["episodes"] - e["episodes_done"], key, e["attempts"][-1]["pid"]) for key, e in ledger.items()
                       if not e["done"] and e["attempts"] and 1 <= e["episodes_done"] < e["episodes"]]
            if not running:
                continue
            _, key, pid = max(running)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(1.5)
            if _ledger(out)[key]["done"]:
                os.kill(pid, signal.SIGCONT)
                continue
            os.kill(pid, signal.SIGKILL)
            killed.append((key, pid))

    watcher = threading.Thread(target=killer, daemon=True)
    watcher.start()
    try:
        results = run_study_ray(load_study(study), out, address=cluster.address, engine="general", shard_runs=2,
                                progress=False)
    finally:
        stop.set()
        watcher.join()
    write_sweep_outputs(load_study(study), results, out)
    assert killed, "no shard could be killed mid-run"
    _assert_same_results(ref_results, results)
    _assert_same_outputs(ref, out)
    ledger = _ledger(out)
    key, pid = killed[0]
    assert [a["pid"] for a in ledger[key]["attempts"]][0] == pid and len(ledger[key]["attempts"]) == 2
    assert ledger[key]["finished_by"]["pid"] != pid
    assert all(len(e["attempts"]) == 1 for k, e in ledger.items() if k != key)  # finished shards ran once
    _assert_only_loopback(cluster.groups)
