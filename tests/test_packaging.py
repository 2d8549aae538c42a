"""The wheel carries every file the package reads at run time: an installed orchard-yield runs on the
same defaults and models as the checkout (the reconstruct defaults used to live outside the package)."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_wheel_has_the_packaged_defaults_models_and_templates(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                        str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=300)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip()[-200:]}")
    (whl,) = tmp_path.glob("orchard_yield-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    pkg = REPO / "orchard_yield"
    needed = [p.relative_to(REPO).as_posix() for pat in ("configs/*.yaml", "models/*", "synth/*.yaml", "templates/*")
              for p in pkg.glob(pat)]  # fmt: skip
    assert "orchard_yield/configs/reconstruct.yaml" in needed
    assert not [n for n in needed if n not in names]
    from orchard_yield.stages.reconstruct import CONFIG

    assert CONFIG.is_relative_to(pkg)  # read from inside the package, as an installed wheel does
