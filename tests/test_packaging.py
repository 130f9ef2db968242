"""Packaging per role: the vehicle's install (``.[vehicle]``: no Rerun, no matplotlib),
non-editable into a fresh venv, runs the vehicle's launcher, and nothing the vehicle
runs imports Rerun or matplotlib at start-up.

The install reuses this checkout's pip (``pip --python``: no pip bootstrap in the new
venv) and its cache and package indexes (nothing is fetched beyond them); it takes
18-25 s on the 2-core machine of docs/performance.md.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: what a wheel of seaservo is built from (pyproject.toml: packages and the readme)
SOURCES = ("pyproject.toml", "README.md", "common", "services", "seaservo", "deploy")


def _run(*argv: str | Path, cwd: Path, timeout: float = 120.0) -> str:
    done = subprocess.run(
        [str(a) for a in argv], cwd=cwd, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, (argv, done.stdout[-2000:], done.stderr[-2000:])
    return done.stdout


def test_the_vehicle_installs_without_rerun_or_matplotlib_and_its_launcher_runs(
    tmp_path: Path,
) -> None:
    t0 = time.monotonic()
    src = tmp_path / "src"  # a copy: pip builds in the source tree, not in this checkout
    src.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            skip = shutil.ignore_patterns("__pycache__", "*.egg-info")
            shutil.copytree(REPO / name, src / name, ignore=skip)
        else:
            shutil.copy2(REPO / name, src / name)
    venv = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp_path)
    py, exe = venv / "bin" / "python", venv / "bin" / "seaservo"
    _run(sys.executable, "-m", "pip", "--python", py, "install", "--quiet",
         f"{src}[vehicle]", cwd=tmp_path, timeout=900.0)  # fmt: skip
    t_install = time.monotonic() - t0
    help_text = _run(exe, "launch", "--role", "vehicle", "--help", cwd=tmp_path)
    assert "--role {vehicle,topside,sim}" in help_text and "(default: none)" in help_text
    probe = (
        "import importlib.util, sys; import seaservo, seaservo.launch, seaservo.commands.launch,"
        " services.vision.service, services.actuator.service;"
        " print(seaservo.__file__);"
        " print([m for m in ('rerun', 'matplotlib') if importlib.util.find_spec(m)]);"
        " print(sorted({m.split('.')[0] for m in sys.modules} & {'rerun', 'matplotlib'}))"
    )
    where, installed, imported = _run(py, "-c", probe, cwd=tmp_path).splitlines()
    assert where.startswith(str(venv)), where  # non-editable: the code is in the venv
    assert installed == "[]" and imported == "[]"
    shown = _run(exe, "config", "show", "--config", src / "deploy" / "vehicle.toml", cwd=tmp_path)
    assert "# defaults" in shown  # common/default.toml is in the package
    view = subprocess.run([exe, "view", str(tmp_path)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert view.returncode == 1 and "seaservo[topside]" in view.stderr, view.stderr
    print(f"vehicle install {t_install:.1f} s, test {time.monotonic() - t0:.1f} s")
