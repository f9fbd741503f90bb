"""`python -m elasticurve` solves the default scene, prints a summary and saves a PNG."""

import subprocess
import sys


def test_cli_runs_default_scene(tmp_path):
    out = tmp_path / "scene.png"
    result = subprocess.run([sys.executable, "-m", "elasticurve", "--output", str(out), "--cache-dir", ""],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "converged to a local minimum" in result.stdout
    assert "energy E/Sigma" in result.stdout and "stretch in" in result.stdout
    assert out.exists() and out.stat().st_size > 10_000
