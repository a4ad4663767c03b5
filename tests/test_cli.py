"""Command line: version, help, and one-line errors with exit status 2."""

import subprocess
import sys

from photoforce import __version__
from photoforce.cli import main


def test_version_and_help():
    done = subprocess.run([sys.executable, "-m", "photoforce.cli", "--version"],
                          capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == f"photoforce {__version__}"
    done = subprocess.run([sys.executable, "-m", "photoforce.cli", "--help"],
                          capture_output=True, text=True)
    assert done.returncode == 0
    for command in ("run", "simulate"):
        assert command in done.stdout


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "usage: photoforce" in capsys.readouterr().out


def test_missing_scene_is_one_line_error(tmp_path, capsys):
    assert main(["run", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"photoforce run: {tmp_path / 'scene.toml'}: config file not found"


def test_a_shear_that_cannot_reach_its_ratio_is_one_line_error(tmp_path, capsys):
    """A protocol that fails in the simulation (τ/γ short of the target by the give-up
    strain) names the config and says why; no traceback (PackingError escaped before)."""
    config = tmp_path / "sim.toml"
    config.write_text("[simulation]\nn = 30\npressure = 1e-3\nwalls = true\n"
                      "shear_to_stress_ratio = 0.95\nshear_step = 0.05\n")
    assert main(["simulate", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"photoforce simulate: {config}: τ/γ reached only ")
    assert "< 0.95" in err and "\n" not in err


def test_bad_simulation_config_is_one_line_error(tmp_path, capsys):
    config = tmp_path / "sim.toml"
    config.write_text("[simulation]\nn = 10\npressure = -1.0\n")
    assert main(["simulate", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "simulation.pressure must be > 0" in err and "\n" not in err
