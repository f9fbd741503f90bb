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


def test_export_cache_gives_the_same_solution_and_skips_lambdas(tmp_path):
    import math

    import jax.numpy as jnp

    import elasticurve as ec
    from elasticurve._export_cache import scene_signature, solve_cached

    scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1, nu=0.5),
                     heading=math.atan2(0.7, 0.4))
    cached = solve_cached(scene, nodes=32, cache_dir=str(tmp_path))
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1
    again = solve_cached(scene, nodes=32, cache_dir=str(tmp_path))
    plain = ec.solve(scene, nodes=32)
    assert float(cached.energy) == float(again.energy)
    assert abs(float(cached.energy) / float(plain.energy) - 1) < 1e-12
    custom = scene.replace(surface=ec.Surface(lambda u, v: jnp.stack([jnp.cos(v), jnp.sin(v), u])))
    assert scene_signature(custom) is None
