"""Peak memory of a first solve against the node count, for `_checks.program_fits`.

Each row is a fresh process (no persistent cache) solving the default scene (unit
cylinder, kbar 0.7, taubar 0.4, fd2, Newton): its peak resident set (ru_maxrss) covers
tracing, compiling and running. A least-squares line through the rows gives the base and
the cost per node; `elasticurve/_checks.py` takes an upper bound (the smallest row plus the
largest marginal cost per node) to refuse node counts whose program would not fit the
machine. Writes benchmarks/results/memory_per_node.md.
"""

import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
NODES = (1024, 8192, 32768, 65536, 131072, 262144)
CHILD = """
import resource, sys, time, jax
jax.config.update("jax_enable_x64", True)
import elasticurve as ec
n = int(sys.argv[1])
scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), heading=1.0517)
began = time.perf_counter()
sol = ec.solve(scene, nodes=n, warn=False)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, time.perf_counter() - began, int(sol.status))
"""


def main():
    rows = []
    for n in NODES:
        out = subprocess.run([sys.executable, "-c", CHILD, str(n)], capture_output=True, text=True, check=True,
                             cwd=os.path.dirname(HERE), env=dict(os.environ, JAX_ENABLE_X64="1"))
        peak, seconds, status = out.stdout.split()[-3:]
        rows.append((n, float(peak), float(seconds), int(status)))
        print(rows[-1], flush=True)
    n = np.array([r[0] for r in rows], float)
    peak = np.array([r[1] for r in rows])
    slope, base = np.polyfit(n, peak, 1)
    lines = ["# Peak memory of a first solve against the node count", "",
             "Fresh process per row, no persistent cache; the default scene (cylinder helix), fd2, Newton.",
             "Other sessions were compiling on this 2-core machine at the time (times are high; memory is not",
             "affected).", "", "| nodes | peak RSS (MB) | first solve (s) | status |", "|---|---|---|---|"]
    lines += [f"| {r[0]} | {r[1] / 2**20:.0f} | {r[2]:.1f} | {r[3]} |" for r in rows]
    marginal = np.diff(peak) / np.diff(n)
    bound = peak[0] + marginal.max() * (1e6 - n[0])
    lines += ["", f"Least-squares line: {base / 1e9:.3f} GB + {slope / 1e3:.2f} kB per node "
                  f"(10^6 nodes: {(base + slope * 1e6) / 1e9:.1f} GB).",
              "Marginal cost between consecutive rows (kB per node): "
              + ", ".join(f"{m / 1e3:.2f}" for m in marginal) + ".",
              f"`_checks.program_fits` takes the upper bound {peak[0] / 1e9:.2f} GB (the smallest row) + "
              f"{marginal.max() / 1e3:.1f} kB per node (the largest marginal cost): 10^6 nodes "
              f"{bound / 1e9:.1f} GB, above the >10 GB the issue saw while 10^6 nodes compiled."]
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "memory_per_node.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
