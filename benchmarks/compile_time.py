"""Compile-time targets: the first call in a fresh process, with and without the persistent
compilation cache, with and without `ec.use_fast_compilation()`, and a retracing check.

Each measurement runs in its own Python process (a first call is only first once). Writes
benchmarks/results/compile_time.md and compile_time.csv.

Run:  python benchmarks/compile_time.py
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import tempfile

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

CHILD = r"""
import json, math, sys, time
t0 = time.perf_counter()
import elasticurve as ec
fast, cache = sys.argv[1] == "1", sys.argv[2]
if fast:
    ec.use_fast_compilation()
import jax
jax.config.update("jax_enable_x64", True)
if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
t_import = time.perf_counter() - t0
scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1, nu=0.5),
                 tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4))
t1 = time.perf_counter()
first = ec.solve(scene, nodes=64)
t_first = time.perf_counter() - t1
warm = min(ec.solve(scene, nodes=64).time for _ in range(5))
from elasticurve._solve import _solve_compiled
before = _solve_compiled._cache_size()
for kappa, tau, gamma, nu, tether, heading, radius in [(0.5, 0.1, 0.05, 0.3, (0.2, 0.1), 0.3, 1.3),
                                                       (1.2, -0.4, 0.2, 0.0, (-1.0, 2.0), 2.0, 0.7)]:
    other = ec.Scene(ec.surfaces.cylinder(radius), ec.ReferenceCurve(kappa=kappa, tau=tau),
                     ec.Rod(gamma=gamma, nu=nu), tether=tether, heading=heading)
    ec.solve(other, nodes=64, warn=False)
print(json.dumps(dict(import_s=t_import, first_call_s=t_first, warm_ms=1e3 * warm,
                      recompiles_when_values_change=_solve_compiled._cache_size() - before,
                      converged=bool(first.converged))))
"""


def run(fast, cache):
    out = subprocess.run([sys.executable, "-c", CHILD, "1" if fast else "0", cache], capture_output=True,
                         text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    os.makedirs(RESULTS, exist_ok=True)
    rows = []
    for fast in (False, True):
        with tempfile.TemporaryDirectory() as cache:
            for attempt in ("empty cache", "cache from the previous process"):
                r = run(fast, cache) | {"fast_compilation": fast, "cache": attempt}
                rows.append(r)
                print(r, flush=True)
        r = run(fast, "") | {"fast_compilation": fast, "cache": "no cache"}
        rows.append(r)
        print(r, flush=True)
    with open(os.path.join(RESULTS, "compile_time.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| use_fast_compilation | persistent cache | import (s) | first ec.solve (s) | warm (ms) "
             "| recompiles when values change |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['fast_compilation']} | {r['cache']} | {r['import_s']:.2f} | {r['first_call_s']:.2f} "
                     f"| {r['warm_ms']:.2f} | {r['recompiles_when_values_change']} |")
    with open(os.path.join(RESULTS, "compile_time.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
