"""Wall time of `python -m elasticurve --help` and of a refused option, in fresh processes.

Parsing and checking import neither JAX nor the rest of the library (issue 18: `--help`
took 3.9 s on a quiet machine when the CLI imported JAX first). For scale, the script also
times an empty interpreter and `import jax`, what every call paid before. Each command
runs REPEATS times from the repository root; the table gives the median, min and max.

    flock /work/bench.lock python benchmarks/cli_help.py   # writes results/cli_help.md
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results", "cli_help.md")
REPEATS = 15
COMMANDS = [
    ("python -m elasticurve --help", ["-m", "elasticurve", "--help"], 0),
    ("python -m elasticurve sweep --help", ["-m", "elasticurve", "sweep", "--help"], 0),
    ("python -m elasticurve --nu 0.7 (refused)", ["-m", "elasticurve", "--nu", "0.7"], 2),
    ("python -c pass (interpreter start)", ["-c", "pass"], 0),
    ("python -c 'import jax' (paid before the fix)", ["-c", "import jax"], 0),
]


def wall_times(args, code):
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True)
        times.append(time.perf_counter() - start)
        if result.returncode != code:
            raise RuntimeError(f"{args} exited with {result.returncode}: {result.stderr[-500:]}")
    return times


def imports_jax(args):
    result = subprocess.run([sys.executable, "-X", "importtime", *args], cwd=ROOT, capture_output=True, text=True)
    names = [line.rsplit("|", 1)[1].strip() for line in result.stderr.splitlines()
             if line.startswith("import time:") and "|" in line]
    return any(n == "jax" or n.startswith("jax.") for n in names)


def main():
    rows = []
    for label, args, code in COMMANDS:
        times = wall_times(args, code)
        rows.append((label, statistics.median(times), min(times), max(times), imports_jax(args)))
        print(f"{label}: median {rows[-1][1]:.3f} s")
    lines = [
        "# `python -m elasticurve --help`: wall time in a fresh process",
        "",
        f"Written by `benchmarks/cli_help.py`: each command run {REPEATS} times from the repository root",
        f"(Python {sys.version.split()[0]}, {os.cpu_count()} CPUs). Other sessions were compiling JAX",
        "programs on the machine at the time, so the timings may be a little high.",
        "",
        "| command | median (s) | min (s) | max (s) | imports jax |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {label} | {med:.3f} | {lo:.3f} | {hi:.3f} | {'yes' if jax else 'no'} |"
              for label, med, lo, hi, jax in rows]
    lines += ["", "Before this change the CLI imported JAX (and the library) before parsing: 3.9 s for",
              "`--help` on a quiet machine, 23.5 s on a busy one (issue 18).", ""]
    with open(RESULTS, "w") as handle:
        handle.write("\n".join(lines))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
