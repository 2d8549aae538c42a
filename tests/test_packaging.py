"""An installed wheel runs like the checkout: same defaults, same models, same bytes (the reconstruct defaults
once lived outside the package, so a wheel silently ran on others).

The wheel goes into a fresh venv that sees the checkout venv's third-party packages through a .pth line
(site-packages added that way do not run their own .pth files, so the checkout's editable install stays
out) and runs from a folder outside the repository."""

from __future__ import annotations

import hashlib
import os
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO_PHOTOS = REPO / "examples" / "uav_row" / "images"


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory):
    """(python of a clean venv with the wheel installed, the wheel)."""
    d = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                        str(d), str(REPO)], capture_output=True, text=True, timeout=300)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip()[-200:]}")
    (whl,) = d.glob("orchard_yield-*.whl")
    env_dir = d / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    Path(purelib, "checkout_deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    r = subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--ignore-installed", str(whl)],
                       capture_output=True, text=True, timeout=300, env=_env())  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot install the wheel: {r.stderr.strip()[-200:]}")
    return py, whl


def _env() -> dict[str, str]:
    return {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, "ORCHARD_YIELD_QUIET": "1"}


def _run(py, *args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([str(py), "-m", "orchard_yield.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=_env(), timeout=900)  # fmt: skip


def test_wheel_has_the_models_and_templates(wheel_env):
    _, whl = wheel_env
    names = set(zipfile.ZipFile(whl).namelist())
    pkg = REPO / "orchard_yield"
    needed = [p.relative_to(REPO).as_posix() for pat in ("models/*", "synth/*.yaml", "templates/*")
              for p in pkg.glob(pat)]  # fmt: skip
    assert "orchard_yield/models/default.pt" in needed
    assert not [n for n in needed if n not in names]


def test_installed_wheel_has_the_checkouts_defaults_and_bytes(wheel_env, tmp_path):
    py, _ = wheel_env
    where = subprocess.run([py, "-c", "import orchard_yield; print(orchard_yield.__file__)"], capture_output=True,
                           text=True, cwd=tmp_path, env=_env(), check=True).stdout  # fmt: skip
    assert str(REPO) not in where  # the wheel's copy, not the checkout
    installed = _run(py, "defaults", cwd=tmp_path)
    checkout = _run(sys.executable, "defaults", cwd=REPO)
    assert installed.returncode == 0 and installed.stdout == checkout.stdout and "reconstruct:" in installed.stdout
    # the flow of `make demo` after reconstruct, on a small cloud: same bytes from both
    from orchard_yield.io import write_cloud
    from orchard_yield.synth import generate_tile

    cloud, _ = generate_tile(seed=3, sensor="TLS", n_points=15_000)
    write_cloud(tmp_path / "block.ply", cloud)
    sums = {}
    for name, interpreter, cwd in (("wheel", py, tmp_path), ("checkout", sys.executable, REPO)):
        # (the checkout runs with the interpreter of this test, in the repository: its editable package)
        ws = tmp_path / name / "blockA"  # the same block name: the report names its files by it
        r = _run(interpreter, "run", tmp_path / "block.ply", "-w", ws, "--pipeline", REPO / "pipelines" / "tls_scan.yaml",
                 cwd=cwd)  # fmt: skip
        assert r.returncode == 0, r.stderr
        sums[name] = {p.relative_to(ws).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                      for p in sorted(ws.rglob("*")) if p.is_file() and p.suffix in (".parquet", ".csv", ".ply", ".npz")}
    assert sums["wheel"] == sums["checkout"] and any(k.startswith("count/") for k in sums["wheel"])


@pytest.mark.slow
def test_installed_wheel_runs_the_demo(wheel_env, tmp_path):
    """`make demo`'s command, from the wheel: photos → reconstruct → … → report."""
    py, _ = wheel_env
    ws = tmp_path / "blockA_2026-08-20"
    r = _run(py, "run", DEMO_PHOTOS, "-w", ws, "--pipeline", REPO / "pipelines" / "uav_flight.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (ws / "count" / "per_tree.csv").is_file() and (ws / "report" / "report.html").is_file()
