"""What XLA's HLO passes cost the library's programs, and what skipping one changes.

`_compilation.SKIPPED_PASSES` turns off XLA's loop-invariant code motion in every program
the library compiles. This script shows why and what it costs, on the three stages of a
solve (start, minimisation, report) for three scenes at 64 nodes (the default cylinder
scene, the sphere with its two charts, a user's saddle `(u, v, (u^2 - v^2)/2)`), fd2, and
on the minimisation stage with the spline and Chebyshev:

1. Compile time per stage with the library's options ("skipped") and with the pass back on
   ("with LICM"), the two compiled alternately in one process, `--rounds` rounds with JAX's
   caches cleared before each: the median wall time and CPU time (user + system; XLA's code
   generation runs on several threads) and XLA's kernel count. Alternating in one process
   keeps the comparison fair on a host whose speed drifts (this one's doubles within hours);
   the least of the rounds is the figure least touched by the host's slow spells.
2. Where the minimisation stage's compile time goes: `jax.profiler` timings of XLA's pass
   pipeline (the serial HLO passes, the code generation) for each fd2 scene, both ways.
3. Warm run time of the minimisation stage, both compiled programs in one process, called
   alternately `--calls` times each: minimum and median, and the largest difference of the
   two results' unknowns (rounding: the pass changes which fusions XLA forms).

Writes benchmarks/results/xla_passes.md (and .csv).
Run:  python benchmarks/xla_passes.py [--rounds 4] [--calls 150]
"""

from __future__ import annotations

import argparse
import collections
import csv
import functools
import glob
import gzip
import json
import math
import os
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

import elasticurve as ec
from elasticurve import _compilation, _solve

jax.config.update("jax_enable_x64", True)

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
LIBRARY = dict(_compilation.COMPILER_OPTIONS)
WITH_LICM = {k: v for k, v in LIBRARY.items() if k != "xla_disable_hlo_passes"}
VARIANTS = {"skipped": LIBRARY, "with LICM": WITH_LICM}


def scenes():
    return {
        "cylinder (default scene)": ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                                             ec.Rod(gamma=0.1), tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4)),
        "sphere (two charts)": ec.Scene(ec.surfaces.sphere(), ec.ReferenceCurve(kappa=1.5), ec.Rod(gamma=0.1),
                                        tether=(1.0, 0.0), heading=0.0),
        "user saddle": ec.Scene(ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * (u**2 - v**2)])),
                                ec.ReferenceCurve(kappa=-1.2, tau=-0.3), ec.Rod(gamma=0.1), tether=(0.0, 0.0),
                                heading=0.3),
    }


def stages_of(scene, nodes, discretisation):
    """(name, function, args) of the three stages, built as `_solve.run_stages` builds them."""
    options = _solve.make_options(nodes, "newton", discretisation, scene=scene)
    start_o, minimise_o, report_o = _solve._stage_options(options)
    problem, x0, unresolved = jax.jit(functools.partial(_solve.problem_and_start, options=start_o))(scene)
    result = jax.jit(functools.partial(_solve.minimise, options=minimise_o))(problem, x0)
    return [("start", functools.partial(_solve.problem_and_start, options=start_o), (scene,)),
            ("minimise", functools.partial(_solve.minimise, options=minimise_o), (problem, x0)),
            ("report", functools.partial(_solve.report, options=report_o), (problem, unresolved, result))]


def cpu_seconds():
    t = os.times()
    return t.user + t.system


def compile_once(function, args, options):
    jax.clear_caches()  # the same program compiles again, not from JAX's in-memory cache
    lowered = jax.jit(function, compiler_options=options).lower(*args)
    cpu, wall = cpu_seconds(), time.perf_counter()
    compiled = lowered.compile()
    return compiled, time.perf_counter() - wall, cpu_seconds() - cpu


def compile_table(rounds):
    rows = []
    cases = [(name, scene, 64, "fd2") for name, scene in scenes().items()]
    cylinder = scenes()["cylinder (default scene)"]
    cases += [("cylinder (default scene)", cylinder, 64, "spline"),
              ("cylinder (default scene)", cylinder, 24, "chebyshev")]
    for name, scene, nodes, disc in cases:
        stages = stages_of(scene, nodes, disc)
        if disc != "fd2":
            stages = [s for s in stages if s[0] == "minimise"]
        for stage, function, args in stages:
            times = {v: ([], []) for v in VARIANTS}
            kernels = {}
            for _ in range(rounds):
                for variant, options in VARIANTS.items():
                    compiled, wall, cpu = compile_once(function, args, options)
                    times[variant][0].append(wall)
                    times[variant][1].append(cpu)
                    kernels[variant] = compiled.as_text().count(" fusion(")
            row = dict(scene=name, discretisation=f"{disc} {nodes}", stage=stage)
            for variant in VARIANTS:
                row[f"{variant} wall s"] = statistics.median(times[variant][0])
                row[f"{variant} min wall s"] = min(times[variant][0])
                row[f"{variant} cpu s"] = statistics.median(times[variant][1])
                row[f"{variant} min cpu s"] = min(times[variant][1])
                row[f"{variant} kernels"] = kernels[variant]
            rows.append(row)
            print(f"  {name} {disc} {stage}: " + ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}"
                                                          for k, v in row.items() if k not in ("scene", "stage")),
                  flush=True)
    return rows


PASSES = ("HLO passes through layout assignment", "HLO passes after layout assignment", "simplification",
          "while-loop-invariant-code-motion", "simplify-while-loops", "post_scatter_expansion_simplification",
          "fusion", "Codegen")


def pass_profile(scene):
    """{variant: {pass: seconds}} for the scene's minimisation stage (fd2, 64 nodes)."""
    _, function, args = stages_of(scene, 64, "fd2")[1]
    out = {}
    for variant, options in VARIANTS.items():
        jax.clear_caches()
        lowered = jax.jit(function, compiler_options=options).lower(*args)
        directory = tempfile.mkdtemp(prefix="xla-passes-")
        with jax.profiler.trace(directory, create_perfetto_trace=True):
            lowered.compile()
        trace = glob.glob(os.path.join(directory, "**", "*.trace.json.gz"), recursive=True)[0]
        events = json.load(gzip.open(trace))
        events = events["traceEvents"] if isinstance(events, dict) else events
        totals = collections.Counter()
        for event in events:
            if event.get("ph") == "X":
                totals[event["name"]] += event.get("dur", 0) / 1e6
        # A pipeline is timed under its own name and, nested inside it, under its name with the
        # module's ("simplification (jit_minimise)"): count it once.
        out[variant] = {name: max(totals.get(name, 0.0), totals.get(f"{name} (jit_minimise)", 0.0))
                        for name in PASSES}
        print(f"  profile {variant}: " + ", ".join(f"{k} {v:.2f}" for k, v in out[variant].items()), flush=True)
    return out


def warm_table(calls):
    rows = []
    cylinder = scenes()["cylinder (default scene)"]
    cases = [(name, scene, 64, "fd2") for name, scene in scenes().items()]
    cases += [("cylinder (default scene)", cylinder, 64, "spline"),
              ("cylinder (default scene)", cylinder, 24, "chebyshev")]
    for name, scene, nodes, disc in cases:
        _, function, args = stages_of(scene, nodes, disc)[1]
        programs = {v: compile_once(function, args, options)[0] for v, options in VARIANTS.items()}
        results = {v: jax.block_until_ready(p(*args)) for v, p in programs.items()}
        samples = {v: [] for v in VARIANTS}
        for _ in range(calls):
            for variant, program in programs.items():
                began = time.perf_counter()
                jax.block_until_ready(program(*args))
                samples[variant].append(time.perf_counter() - began)
        difference = float(jnp.max(jnp.abs(results["skipped"].x - results["with LICM"].x)))
        row = dict(scene=name, discretisation=f"{disc} {nodes}",
                   iterations=f"{int(results['skipped'].iterations)} / {int(results['with LICM'].iterations)}",
                   max_unknown_difference=difference)
        for variant in VARIANTS:
            row[f"{variant} min ms"] = 1e3 * min(samples[variant])
            row[f"{variant} median ms"] = 1e3 * statistics.median(samples[variant])
        rows.append(row)
        print(f"  warm {name} {disc}: {row}", flush=True)
    return rows


def write(compile_rows, profile, warm_rows):
    lines = ["# XLA's loop-invariant code motion: skipped (the library's programs) or run", "",
             "Each compile: JAX's caches cleared, one stage lowered, `compile()` timed; the two option sets "
             "alternately in one process, medians over the rounds. CPU is user + system of the process "
             "(XLA's code generation runs on several threads).", "",
             "| scene | discretisation | stage | wall s skipped / with LICM: median (min) | "
             "CPU s skipped / with LICM: median (min) | kernels skipped / with LICM |", "|---|---|---|---|---|---|"]
    for r in compile_rows:
        lines.append(f"| {r['scene']} | {r['discretisation']} | {r['stage']} | {r['skipped wall s']:.2f} / "
                     f"{r['with LICM wall s']:.2f} ({r['skipped min wall s']:.2f} / {r['with LICM min wall s']:.2f}) | "
                     f"{r['skipped cpu s']:.2f} / {r['with LICM cpu s']:.2f} ({r['skipped min cpu s']:.2f} / "
                     f"{r['with LICM min cpu s']:.2f}) | {r['skipped kernels']} / {r['with LICM kernels']} |")
    names = list(profile)
    lines += ["", "## Where the minimisation stage compiles (fd2, 64 nodes; jax.profiler, seconds, one compile each)",
              "", "| pass or phase | " + " | ".join(f"{n}: skipped / with LICM" for n in names) + " |",
              "|---|" + "---|" * len(names)]
    for name in PASSES:
        cells = [f"{profile[n]['skipped'][name]:.3f} / {profile[n]['with LICM'][name]:.3f}" for n in names]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "The HLO passes run on one thread; the code generation (`Codegen`) on several.", "",
              "## Warm run of the minimisation stage (both programs in one process, called alternately)", "",
              "| scene | discretisation | iterations skipped / with LICM | min ms skipped / with LICM | "
              "median ms skipped / with LICM | largest difference of the unknowns |", "|---|---|---|---|---|---|"]
    for r in warm_rows:
        lines.append(f"| {r['scene']} | {r['discretisation']} | {r['iterations']} | {r['skipped min ms']:.3f} / "
                     f"{r['with LICM min ms']:.3f} | {r['skipped median ms']:.3f} / {r['with LICM median ms']:.3f} | "
                     f"{r['max_unknown_difference']:.1e} |")
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "xla_passes.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    with open(os.path.join(RESULTS, "xla_passes.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=sorted({k for r in compile_rows + warm_rows for k in r}))
        writer.writeheader()
        for r in compile_rows + warm_rows:
            writer.writerow(r)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=150)
    args = parser.parse_args()
    if "xla_disable_hlo_passes" not in LIBRARY:
        sys.exit("this jaxlib gets no compile options from elasticurve (_compilation._jaxlib_tested)")
    print("compile times ...", flush=True)
    compile_rows = compile_table(args.rounds)
    print("pass profiles ...", flush=True)
    profile = {name: pass_profile(scene) for name, scene in scenes().items()}
    print("warm runs ...", flush=True)
    warm_rows = warm_table(args.calls)
    write(compile_rows, profile, warm_rows)


if __name__ == "__main__":
    main()
