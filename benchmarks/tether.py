"""Free the tether: the gradient loop (`ec.optimize_tether`) against downhill simplex.

For each of the paper's optimised scenes, minimise E*(u0, v0) twice from the same start
inside the same box, with the same inner solver (`solve_raw`, Newton, same node count and
tolerances):

* gradient: `ec.optimize_tether` with its defaults (trust-region Newton on the exact
  envelope gradient and implicit Hessian, inner solves warm-started by dx*/dp; fresh
  solves at a minimum only where E* is below the energy floor, the rod nearly
  stress-free);
* Nelder-Mead: `scipy.optimize.minimize(method="Nelder-Mead", bounds=box)`, each
  evaluation one inner solve, warm-started from the solution nearest the new point.

Reported per scene: final energy, inner solves, wall time (compile excluded, stated
apart), and how many Nelder-Mead solves it took to first reach the gradient loop's energy;
also the gradient loop without fresh solves (`fresh_check=False, probes=0`) and with
`fresh_check=True, probes=8` at every minimum (fresh inner
solves from the scene's own start at the tether, whether the minimum lies on the branch
a fresh solve reaches, and at 8 tethers along the rod; the lowest taken where it lands
lower), and for the helicoid scenes from u0 = 0.6 the solves and E* by probes = 2..16.
For the helicoid scenes started at u0 = 0.6, also an 8-heading multi-start (with the
number of distinct minima it found), and E*(u0) along the inner solves' branches
(continuation in u0, and fresh solves from the geodesic start), which shows why no
descent from u0 = 0.6 reaches the compatible helix at u0 = 1.
Writes benchmarks/results/tether.csv, tether.md, tether_branches.csv and tether_paths.png.

With --atlas (issue 16), only the tether over a pole: the built-in `surfaces.ellipsoid(1,
1.2, 0.8)` with its two polar charts, a rod kbar = 0.4, L = 1 tethered at (0.3, pi/2)
pointing away from the z-pole (E* is least with the rod centred on that pole, the tether
on the far side of it): the gradient loop with the atlas, the same loop on the single
chart (`atlas=False`), and Nelder-Mead on E* in the surface's own coordinates (with the
atlas, so that every evaluation is defined); writes tether_atlas.csv and tether_atlas.md.
(A round sphere has no such scene: every rotation is a symmetry, so E* is constant.)

    python benchmarks/tether.py                # full size (64 nodes)
    python benchmarks/tether.py --nodes 32     # reduced size for development
    python benchmarks/tether.py --atlas        # the tether over a pole only
"""

from __future__ import annotations

import argparse
import csv
import math
import pathlib
import time

import equinox as eqx

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from elasticurve import _envelope, surfaces  # noqa: E402
from elasticurve import _status as ec_status  # noqa: E402
from elasticurve._objective import tether_mask  # noqa: E402
from elasticurve._solve import make_options, run_stages, solve_raw  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
PROBES = 8  # fresh solves along the rod at each minimum, in the fresh-solve runs
INEXTENSIBLE = ec.Rod(gamma=0.1, nu=0.0, extensible=False)  # the paper's helicoid runs
EXTENSIBLE = ec.Rod(gamma=0.1, nu=0.5)  # the paper's hyperbolic-paraboloid runs


def spiral(t):
    return jnp.stack([t * jnp.cos(t), t * jnp.sin(t), t])


def ellipsoid(u, v):
    """The ellipsoid (1.5, 1, 0.7) as a new user writes it: a lambda, no domain, no period."""
    return jnp.stack([1.5 * jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v), 0.7 * jnp.cos(u)])


def scenes(nodes):
    """(name, scene, box, init, note) for each benchmark scene."""
    s = np.asarray(ec.node_positions(nodes, 1.0))
    helix_start = 0.6
    # The helix kbar = taubar = 0.5 lies on the helicoid as the coordinate curve u = 1;
    # start from that shape moved to u0 = 0.6 (u = u0, v = s / sqrt(1 + u0^2), phi = 0)
    # so that the inner solve begins on the branch that the compatible state belongs to.
    helix_init = np.stack([np.full(nodes, helix_start), s / math.sqrt(1 + helix_start**2),
                           np.zeros(nodes)], 1)
    spiral_reference = ec.ReferenceCurve.from_space_curve(spiral, 0.0, 1.0)
    return [
        ("conical spiral on helicoid", ec.Scene(surfaces.helicoid(), spiral_reference, INEXTENSIBLE,
                                                tether=(0.5, 0.0), heading=0.0),
         ((-2.0, 2.0), (-math.pi, math.pi)), None,
         "inextensible, nu = 0; t in [0, 1]"),
        ("planar kbar=-1.1 on hyperbolic paraboloid",
         ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.1), EXTENSIBLE,
                  tether=(0.1, 0.1), heading=0.0),
         ((-1.0, 1.0), (-1.0, 1.0)), None, "extensible, gamma 0.1, nu 0.5"),
        ("helix kbar=-1.2 taubar=-0.3 on hyperbolic paraboloid",
         ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3), EXTENSIBLE,
                  tether=(0.1, 0.1), heading=0.0),
         ((-1.0, 1.0), (-1.0, 1.0)), None, "extensible, gamma 0.1, nu 0.5"),
        ("helix kbar=taubar=0.5 on helicoid (optimum u0=1)",
         ec.Scene(surfaces.helicoid(), ec.ReferenceCurve(kappa=0.5, tau=0.5), INEXTENSIBLE,
                  tether=(helix_start, 0.0), heading=math.pi / 2),
         ((0.2, 2.0), (-math.pi, math.pi)), helix_init, "inextensible, nu = 0; init = helix u = u0"),
        ("helix kbar=taubar=0.5 on helicoid from u0=0.6, extensible",
         ec.Scene(surfaces.helicoid(), ec.ReferenceCurve(kappa=0.5, tau=0.5), EXTENSIBLE,
                  tether=(helix_start, 0.0), heading=math.pi / 2),
         ((0.2, 2.0), (-math.pi, math.pi)), None, "extensible, gamma 0.1, nu 0.5; geodesic start"),
        ("helix kbar=taubar=0.5 on helicoid from u0=0.95, extensible",
         ec.Scene(surfaces.helicoid(), ec.ReferenceCurve(kappa=0.5, tau=0.5), EXTENSIBLE,
                  tether=(0.95, 0.0), heading=math.pi / 2),
         ((0.2, 2.0), (-math.pi, math.pi)), None, "extensible, gamma 0.1, nu 0.5; geodesic start"),
        ("kbar=1, L=2 on ellipsoid (1.5, 1, 0.7)",
         ec.Scene(ec.Surface(ellipsoid, name="ellipsoid (user lambda)"), ec.ReferenceCurve(kappa=1.0, length=2.0),
                  ec.Rod(gamma=0.05, nu=0.3), tether=(math.pi / 2, 0.3), heading=math.pi / 2),
         ((0.1, math.pi - 0.1), (-math.pi, math.pi)), None, "extensible, gamma 0.05, nu 0.3; a valley"),
    ]


class Evaluator:
    """E*(u0, v0) by one inner solve, warm-started from the nearest evaluated point."""

    def __init__(self, scene, nodes, init):
        self.scene = scene
        self.options = make_options(nodes, "newton", "fd2")
        self.solve = jax.jit(lambda sc, x0: solve_raw(sc, x0, self.options))
        self.points, self.nodes, self.energies = [], [], []
        if init is None:
            init = np.asarray(ec.solve(scene, nodes, warn=False).nodes)  # the geodesic guess's minimum
        self.first_init = np.asarray(init)

    def __call__(self, p):
        p = np.asarray(p, dtype=float)
        if self.points:
            k = int(np.argmin([np.sum((p - q) ** 2) for q in self.points]))
            init = self.nodes[k].copy()
            init[:, :2] += p - self.points[k]
        else:
            init = self.first_init.copy()
            init[:, :2] += p - np.asarray(self.scene.tether)
        scene = eqx.tree_at(lambda sc: sc.tether, self.scene, jnp.asarray(p))
        raw = self.solve(scene, jnp.asarray(init))
        energy = float(raw["energy"]) if int(raw["status"]) == 0 else math.inf
        self.points.append(p)
        self.nodes.append(np.stack([np.asarray(raw["u"]), np.asarray(raw["v"]), np.asarray(raw["phi"])], 1))
        self.energies.append(energy)
        return energy if math.isfinite(energy) else 1e3


def run_gradient(scene, nodes, box, init):
    kwargs = dict(box=box, init=init, max_steps=60, warn=False)
    start = time.perf_counter()
    ec.optimize_tether(scene, nodes, **kwargs)  # compile
    compile_time = time.perf_counter() - start
    start = time.perf_counter()
    result = ec.optimize_tether(scene, nodes, **kwargs)
    return result, time.perf_counter() - start, compile_time


def run_nelder_mead(scene, nodes, box, init):
    warm = Evaluator(scene, nodes, init)
    warm(np.asarray(scene.tether))  # compile
    evaluate = Evaluator(scene, nodes, init)
    start = time.perf_counter()
    out = scipy.optimize.minimize(evaluate, np.asarray(scene.tether), method="Nelder-Mead", bounds=box,
                                  options=dict(xatol=1e-8, fatol=1e-16, maxfev=2000, adaptive=False))
    elapsed = time.perf_counter() - start
    return out, evaluate, elapsed


def main():
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", type=int, default=64)
    parser.add_argument("--only", type=int, nargs="*", help="indices of scenes to run")
    parser.add_argument("--branches", action="store_true",
                        help="only rerun the helicoid branches (tether_branches.csv) and rewrite tether.md")
    parser.add_argument("--markdown", action="store_true",
                        help="only rewrite tether.md from this node count's tether.csv and tether_branches.csv")
    parser.add_argument("--atlas", action="store_true", help="only the tether over a pole (tether_atlas.md)")
    args = parser.parse_args()
    if args.atlas:
        run_atlas(args.nodes)
        return
    if args.markdown or args.branches:
        rows, branches = read_results(args.nodes)
        if args.branches:
            branches = helicoid_branches(args.nodes)
            write_branches(branches, args.nodes)
        write_markdown(rows, args.nodes, branches)
        return
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows, paths = [], []
    for index, (name, scene, box, init, note) in enumerate(scenes(args.nodes)):
        if args.only and index not in args.only:
            continue
        print(f"== {name} ({note})", flush=True)
        result, grad_time, compile_time = run_gradient(scene, args.nodes, box, init)
        print(result.summary(), flush=True)
        # The same loop with fresh solves at each minimum (from the scene's own start, at the
        # tether and at PROBES tethers along the rod; the lowest taken where it lands lower).
        checked = ec.optimize_tether(scene, args.nodes, box=box, init=init, max_steps=60, warn=False,
                                     fresh_check=True, probes=PROBES)
        print("fresh solves:", checked.summary(), flush=True)
        plain = ec.optimize_tether(scene, args.nodes, box=box, init=init, max_steps=60, warn=False,
                                   fresh_check=False, probes=0)
        print("no fresh solves:", plain.summary(), flush=True)
        sweep = ""
        if "from u0=0.6" in name or "optimum u0=1" in name:
            sweep = "; ".join(
                f"probes {k}: {r.inner_solves} solves, E* {float(r.energy):.2e} at u0 = {float(r.tether[0]):.4f}"
                for k in (2, 4, 6, 8, 12, 16)
                for r in [ec.optimize_tether(scene, args.nodes, box=box, init=init, max_steps=60, warn=False,
                                             probes=k)])
            print(sweep, flush=True)
        nm, evaluations, nm_time = run_nelder_mead(scene, args.nodes, box, init)
        energies = np.asarray(evaluations.energies)
        best_so_far = np.minimum.accumulate(np.where(np.isfinite(energies), energies, np.inf))
        target = float(result.energy) + 1e-9 * abs(float(result.energy)) + 1e-22
        reached = np.flatnonzero(best_so_far <= target)
        nm_to_match = int(reached[0]) + 1 if reached.size else None
        k = int(np.argmin(np.where(np.isfinite(energies), energies, np.inf)))
        print(f"Nelder-Mead: E {energies[k]:.12e} at {evaluations.points[k]}, {len(energies)} solves "
              f"({nm.message}); reached the gradient energy after {nm_to_match} solves", flush=True)
        multi = None
        if "from u0=0.6" in name or "optimum u0=1" in name:
            headings = np.linspace(-math.pi, math.pi, 8, endpoint=False)
            start = time.perf_counter()
            multi = ec.optimize_tether(scene, args.nodes, box=box, headings=headings, max_steps=60, warn=False)
            multi_time = time.perf_counter() - start
            print("8 headings:", multi.summary(), flush=True)
        rows.append(dict(
            scene=name, note=note, nodes=args.nodes, start_u0=float(scene.tether[0]),
            start_v0=float(scene.tether[1]),
            box=str(box), gradient_energy=float(result.energy), gradient_u0=float(result.tether[0]),
            gradient_v0=float(result.tether[1]), gradient_inner_solves=result.inner_solves,
            gradient_time_s=grad_time, gradient_compile_s=compile_time, gradient_status=int(result.status),
            gradient_message=result.message, nm_energy=float(energies[k]),
            nm_u0=float(evaluations.points[k][0]),
            nm_v0=float(evaluations.points[k][1]), nm_inner_solves=len(energies), nm_time_s=nm_time,
            nm_solves_to_match=nm_to_match, solve_ratio=len(energies) / result.inner_solves,
            energy_ratio=float(result.energy) / float(energies[k]) if energies[k] != 0 else math.nan,
            gradient_valley_du=float(result.valley_direction[0]), gradient_valley_dv=float(result.valley_direction[1]),
            plain_energy=float(plain.energy), plain_u0=float(plain.tether[0]),
            plain_inner_solves=plain.inner_solves, plain_message=plain.message.split(":")[0],
            checked_energy=float(checked.energy), checked_u0=float(checked.tether[0]),
            checked_inner_solves=checked.inner_solves, checked_fresh_energy=float(checked.fresh_energy),
            checked_switches=int(checked.branch_switches), checked_status=int(checked.status),
            checked_message=checked.message.split(":")[0], probe_sweep=sweep,
            multi_energy=float(multi.energy) if multi else math.nan,
            multi_u0=float(multi.tether[0]) if multi else math.nan,
            multi_inner_solves=multi.inner_solves if multi else 0,
            multi_distinct_minima=multi.n_distinct_minima if multi else 0,
            multi_time_s=multi_time if multi else math.nan,
            multi_starts=("; ".join(
                f"heading {float(h):+.3f}: {int(n)} solves, E* {float(e):.3e} at u0 = {float(t[0]):.4f}"
                for h, n, e, t in zip(multi.headings, multi.starts.inner_solves, multi.starts.energy,
                                      multi.starts.tether, strict=True)) if multi else ""),
            multi_minima=("; ".join(
                f"{float(multi.starts.energy[i]):.4e} at u0 = {float(multi.starts.tether[i][0]):.4f}"
                for i in [int(np.flatnonzero(multi.minimum_index == c)[0]) for c in range(multi.n_distinct_minima)])
                if multi else "")))
        accepted = np.asarray(result.path.accepted)
        paths.append((name, box, np.asarray(result.path.tether)[accepted], np.asarray(evaluations.points)))
    branches = helicoid_branches(args.nodes) if not args.only or 4 in args.only else None
    write(rows, paths, args.nodes, branches)


def helicoid_branches(nodes):
    """E*(u0) of the helicoid helix (extensible), v0 = 0, along branches of inner minima:
    continuation in steps of 0.005 with the outer loop's own predictor (nodes + dx*/dp du0,
    `_envelope._tether_model`), recording E*, dE*/du0, d2E*/du0^2 and the lowest eigenvalue
    of the inner Hessian (pinned tether), which falls to ~0 where a branch ends at a fold.
    Branches: A from the geodesic start at u0 = 0.6 upwards (the one the loop follows from
    there), C from the compatible helix at u0 = 1 downwards, B from the geodesic start at
    u0 = 0.8 both ways. Beside each, a fresh solve from the geodesic start at that u0
    (fresh_energy, fresh_u_max: the landscape of independent solves)."""
    scene = scenes(nodes)[4][1]
    options = make_options(nodes, "newton", "fd2")
    model = jax.jit(lambda sc, x, lam, v, g, h: _envelope._tether_model(sc, x, lam, v, g, h, options))
    mask = tether_mask(nodes, 3)

    def solve(u0, init):
        sc = eqx.tree_at(lambda s: s.tether, scene, jnp.asarray([u0, 0.0]))
        raw, res, _ = run_stages(sc, init, options)
        x = _envelope.raw_nodes(raw).reshape(-1)
        energy, gradient, hessian, tangent, _, _ = model(sc, x, res.lam, res.objective, res.grad_full,
                                                         res.hessian_full)
        lowest = float(np.linalg.eigvalsh(np.asarray(res.hessian_full.pinned(mask).to_dense()))[0])
        return dict(energy=float(energy), dE_du0=float(gradient[0]), d2E_du02=float(hessian[0, 0]),
                    inner_lowest_eig=lowest, status=int(raw["status"]), iterations=int(raw["iterations"]),
                    nodes=np.asarray(_envelope.raw_nodes(raw)), tangent=np.asarray(tangent))

    def follow(label, start, stop, step):
        out, u0 = [], start
        current = solve(u0, None)
        while (stop - u0) * math.copysign(1.0, step) >= -1e-12:
            fresh = solve(u0, None)  # from the geodesic start, as ec.solve(scene) would
            out.append(dict(branch=label, u0=round(u0, 6), **{k: v for k, v in current.items()
                                                             if k not in ("nodes", "tangent")},
                            u_min=float(current["nodes"][:, 0].min()), u_max=float(current["nodes"][:, 0].max()),
                            fresh_energy=fresh["energy"], fresh_u_max=float(fresh["nodes"][:, 0].max())))
            guess = current["nodes"] + (current["tangent"] @ np.array([step, 0.0])).reshape(nodes, 3)
            u0 += step
            current = solve(u0, jnp.asarray(guess))
        return out

    return (follow("A", 0.6, 0.80, 0.005) + follow("C", 1.0, 0.76, -0.005)
            + follow("B", 0.8, 0.74, -0.005) + follow("B", 0.805, 1.05, 0.005))


def _segments(branches):
    """The continuations (rows in the order they were solved), each split where the label
    changes or u0 turns, and the index where each first jumps to another branch (a change
    of max u along the rod of several times the step of u0; len(rows) if it never does)."""
    segments, current = [], []
    for row in branches:
        if current and (row["branch"] != current[-1]["branch"] or len(current) >= 2 and (
                (row["u0"] - current[-1]["u0"]) * (current[-1]["u0"] - current[-2]["u0"]) < 0)):
            segments.append(current)
            current = []
        current.append(row)
    segments.append(current)
    out = []
    for rows in segments:
        u0 = np.array([r["u0"] for r in rows])
        u_max = np.array([r["u_max"] for r in rows])
        jumps = np.flatnonzero(np.abs(np.diff(u_max)) > 4 * np.abs(np.diff(u0)))
        out.append((rows, int(jumps[0]) + 1 if jumps.size else len(rows)))
    return out


def branch_summary(branches):
    """Lines for tether.md, one per continuation (rows in the order they were solved): its
    local minima and highest E* while it stays on its branch, and where it leaves it (the
    first step where max u along the rod jumps by several times the step of u0, with the
    lowest eigenvalue of the inner Hessian there against the one at its start)."""
    lines = []
    for rows, end in _segments(branches):
        u0 = np.array([r["u0"] for r in rows])
        energy = np.array([r["energy"] for r in rows])
        on = slice(0, end)
        direction = "up" if u0[-1] > u0[0] else "down"
        minima = [i for i in range(1, end - 1) if energy[i] < energy[i - 1] and energy[i] < energy[i + 1]]
        top = int(np.argmax(energy[on]))
        text = (f"* branch {rows[0]['branch']}, continued {direction} from u0 = {u0[0]:.3f}: E* from "
                f"{energy[0]:.4e}; " + "".join(f"local minimum {energy[i]:.4e} at u0 = {u0[i]:.3f}; " for i in minima)
                + f"highest {energy[top]:.4e} at u0 = {u0[top]:.3f}")
        if end < len(rows):
            last, landed = rows[end - 1], rows[end]
            text += (f"; it ends between u0 = {last['u0']:.3f} and {landed['u0']:.3f}, where the inner Hessian's "
                     f"lowest eigenvalue has fallen to {last['inner_lowest_eig']:.2e} (from "
                     f"{rows[0]['inner_lowest_eig']:.2e} at its start: a fold); the next solve lands on another "
                     f"branch (max u {last['u_max']:.4f} -> {landed['u_max']:.4f}, E* {landed['energy']:.4e})")
        else:
            text += f"; no jump up to u0 = {u0[-1]:.3f} (E* {energy[-1]:.4e})"
        lines.append(text + ".")
    return lines


def fresh_summary(branches):
    """E* of a fresh solve at a few u0, and the continued branch it lands on (the one whose
    E* there agrees to 1e-8 relative, continuations counted only until they jump)."""
    on_branch = [row for rows, end in _segments(branches) for row in rows[:end]]
    parts = []
    for u0 in (0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0):
        rows = [r for r in branches if abs(r["u0"] - u0) < 1e-9]
        if not rows:
            continue
        fresh = rows[0]["fresh_energy"]
        on = sorted({r["branch"] for r in on_branch
                     if abs(r["u0"] - u0) < 1e-9 and abs(r["energy"] - fresh) <= 1e-8 * abs(fresh) + 1e-20})
        parts.append(f"u0 = {u0:.2f}: {fresh:.3e} ({'/'.join(on) if on else 'none of the continued branches'})")
    return "; ".join(parts)


def write(rows, paths, nodes, branches):
    suffix = "" if nodes == 64 else f"_n{nodes}"
    if branches:
        write_branches(branches, nodes)
    with open(RESULTS / f"tether{suffix}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    write_markdown(rows, nodes, branches)
    write_paths(paths, nodes)


def write_branches(branches, nodes):
    suffix = "" if nodes == 64 else f"_n{nodes}"
    with open(RESULTS / f"tether_branches{suffix}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(branches[0]))
        writer.writeheader()
        writer.writerows(branches)


def read_results(nodes):
    """(rows, branches) back from the CSVs `write` wrote, numbers as numbers."""
    suffix = "" if nodes == 64 else f"_n{nodes}"

    def number(text):
        try:
            value = float(text)
        except ValueError:
            return text
        return int(value) if value.is_integer() and "." not in text and "e" not in text.lower() else value

    def load(name):
        path = RESULTS / name
        if not path.exists():
            return None
        with open(path, newline="") as handle:
            return [{k: number(v) for k, v in row.items()} for row in csv.DictReader(handle)]

    return load(f"tether{suffix}.csv"), load(f"tether_branches{suffix}.csv")


def write_markdown(rows, nodes, branches):
    suffix = "" if nodes == 64 else f"_n{nodes}"
    lines = [f"Tether optimisation, {nodes} nodes (fd2, Newton inner solves, rtol 1e-12). Wall times exclude "
             "compilation; the machine was shared (other sessions were compiling on it: timings may be a little high); "
             "the fresh-solve runs' times are left out (their first call compiles their step).", "",
             "| scene | method | E*/Sigma | (u0, v0) | inner solves | wall time [s] | status |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        status = r['gradient_message'].split(':')[0]
        if r["gradient_status"] == ec_status.OUTER_VALLEY:
            status += f", direction (du, dv) = ({r['gradient_valley_du']:.4f}, {r['gradient_valley_dv']:.4f})"
        lines.append(f"| {r['scene']} | gradient | {r['gradient_energy']:.10e} | ({r['gradient_u0']:.5f}, "
                     f"{r['gradient_v0']:.5f}) | {r['gradient_inner_solves']} | {r['gradient_time_s']:.2f} | "
                     f"{status} |")
        lines.append(f"| | Nelder-Mead | {r['nm_energy']:.10e} | ({r['nm_u0']:.5f}, {r['nm_v0']:.5f}) | "
                     f"{r['nm_inner_solves']} (matched gradient E after {r['nm_solves_to_match']}; "
                     f"{r['solve_ratio']:.2f}x the gradient's) | {r['nm_time_s']:.2f} | |")
        if "plain_energy" in r:
            lines.append(f"| | gradient, no fresh solves | {r['plain_energy']:.10e} | ({r['plain_u0']:.5f}, .) | "
                         f"{r['plain_inner_solves']} | | {r['plain_message']} |")
        if "checked_energy" in r:
            fresh = r["checked_fresh_energy"]
            verdict = ("the same branch" if abs(fresh - r["checked_energy"]) <= 1e-8 * abs(r["checked_energy"]) + 1e-30
                       else f"loop's branch lower by {fresh - r['checked_energy']:.3e}" if fresh > r["checked_energy"]
                       else "fresh lower")
            lines.append(f"| | gradient, fresh check + {PROBES} probes at every minimum | {r['checked_energy']:.10e} | "
                         f"({r['checked_u0']:.5f}, .) | {r['checked_inner_solves']} "
                         f"({r['nm_inner_solves'] / r['checked_inner_solves']:.2f}x fewer than Nelder-Mead) | | "
                         f"{r['checked_message']}; {r['checked_switches']} branch switches; fresh solve at the "
                         f"final tether: " + (f"E* {fresh:.4e} ({verdict})" if math.isfinite(fresh) else
                                               "none (E* below the outer tolerance, or no minimum)") + " |")
        if r["multi_inner_solves"]:
            lines.append(f"| | gradient, 8 headings | {r['multi_energy']:.10e} | ({r['multi_u0']:.5f}, .) | "
                         f"{r['multi_inner_solves']} | {r['multi_time_s']:.2f} | {r['multi_distinct_minima']} "
                         f"distinct minima: {r['multi_minima']} |")
    sweeps = [f"* {r['scene']}: {r['probe_sweep']}." for r in rows if r.get("probe_sweep")]
    if sweeps:
        lines += ["", "Fresh solves along the rod at each minimum (`probes=k`, no fresh check at the tether), "
                  "by k:", ""] + sweeps
    starts = [f"* {r['scene']}, 8 headings: {r['multi_starts']}." for r in rows if r["multi_inner_solves"]]
    if starts:
        lines += ["", "Multi-starts, per start:", ""] + starts
    if branches:
        lines += ["", "Branches of inner minima of the helicoid helix (extensible), E*(u0) at v0 = 0, continued "
                  "in steps of 0.005 with the loop's predictor dx*/dp (tether_branches.csv):", ""]
        lines += branch_summary(branches)
        if "fresh_energy" in branches[0]:
            lines += ["", "Fresh solves from the geodesic start (the landscape of independent solves, as "
                      "`ec.solve` at each tether): " + fresh_summary(branches) + "."]
    (RESULTS / f"tether{suffix}.md").write_text("\n".join(lines) + "\n")


def write_paths(paths, nodes):
    suffix = "" if nodes == 64 else f"_n{nodes}"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(paths), figsize=(4.2 * len(paths), 4.0), squeeze=False)
    for ax, (name, box, grad_path, nm_points) in zip(axes[0], paths, strict=True):
        ax.plot(nm_points[:, 0], nm_points[:, 1], ".", color="0.6", ms=3, label="Nelder-Mead evaluations")
        ax.plot(grad_path[:, 0], grad_path[:, 1], "o-", color="C3", ms=4, label="gradient loop (accepted)")
        ax.plot(*grad_path[0], "ks", ms=6, label="start")
        (u_lo, u_hi), (v_lo, v_hi) = box
        ax.add_patch(plt.Rectangle((u_lo, v_lo), u_hi - u_lo, v_hi - v_lo, fill=False, ls="--", color="0.3"))
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("u0")
        ax.set_ylabel("v0")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / f"tether_paths{suffix}.png", dpi=120)


def over_the_pole_scene(atlas=True):
    return ec.Scene(surfaces.ellipsoid(1.0, 1.2, 0.8, atlas=atlas), ec.ReferenceCurve(kappa=0.4, length=1.0),
                    EXTENSIBLE, tether=(0.3, math.pi / 2), heading=0.0)


def run_atlas(nodes):
    """The tether over a pole: the loop with and without the atlas, and Nelder-Mead."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    for label, atlas in (("gradient loop, two charts", True), ("gradient loop, single chart (atlas=False)", False)):
        scene = over_the_pole_scene(atlas)
        start = time.perf_counter()
        ec.optimize_tether(scene, nodes, warn=False)
        first = time.perf_counter() - start
        times = []
        for _ in range(3):
            start = time.perf_counter()
            result = ec.optimize_tether(scene, nodes, warn=False)
            times.append(time.perf_counter() - start)
        print(label, result.summary(), flush=True)
        path = np.asarray(result.path.tether)
        accepted = np.asarray(result.path.accepted)
        y = 1.2 * np.sin(path[accepted, 0]) * np.sin(path[accepted, 1])  # y of the accepted tethers
        # Trials next to the surface's own pole: the quality rule holds them in the x-polar chart.
        quality = np.asarray(scene.surface.chart_quality(0, jnp.asarray(path[:, 0]), jnp.asarray(path[:, 1])))
        rows.append(dict(method=label, energy=float(result.energy), u0=float(result.tether[0]),
                         v0=float(result.tether[1]), inner_solves=result.inner_solves,
                         accepted=int(accepted.sum()), trials_in_x_chart=int(np.sum(quality < 0.5)) if atlas else 0,
                         crossed_pole=bool(y[0] > 0 and y[-1] < -0.1), first_call_s=first,
                         warm_s=float(np.median(times)),
                         status=int(result.status), message=result.message.split(":")[0]))
    scene = over_the_pole_scene(True)
    box = ((1e-3, math.pi - 1e-3), (0.0, 2 * math.pi))
    out, evaluations, nm_time = run_nelder_mead(scene, nodes, box, None)
    energies = np.asarray(evaluations.energies)
    k = int(np.argmin(np.where(np.isfinite(energies), energies, np.inf)))
    target = rows[0]["energy"] * (1 + 1e-9)
    reached = np.flatnonzero(np.minimum.accumulate(np.where(np.isfinite(energies), energies, np.inf)) <= target)
    rows.append(dict(method="Nelder-Mead on E*(u0, v0), own chart, two-chart inner solves",
                     energy=float(energies[k]), u0=float(evaluations.points[k][0]), v0=float(evaluations.points[k][1]),
                     inner_solves=len(energies), accepted=0, trials_in_x_chart=0,
                     crossed_pole=bool(1.2 * math.sin(evaluations.points[k][0])
                                       * math.sin(evaluations.points[k][1]) < -0.1),
                     first_call_s=math.nan,
                     warm_s=nm_time, status=-1,
                     message=f"{out.message}; reached the loop's E* (1e-9) after "
                             f"{int(reached[0]) + 1 if reached.size else 'never'} solves"))
    suffix = "" if nodes == 64 else f"_n{nodes}"
    with open(RESULTS / f"tether_atlas{suffix}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"The tether over a pole (issue 16), {nodes} nodes: `surfaces.ellipsoid(1, 1.2, 0.8)`, kbar = 0.4, "
             "L = 1, gamma 0.1, nu 0.5, tether (0.3, pi/2) with the rod pointing away from the z-pole; E* is "
             "least with the rod centred on that pole (tether on the -y side). fd2, Newton inner solves. "
             "Wall times: first call (tracing and compiling included, persistent cache as found) and the "
             "median of 3 warm calls; other sessions were compiling on the machine at the time, so timings "
             "may be a little high.", "",
             "| method | E*/Sigma | (u0, v0) | inner solves (accepted) | trials held in the x-polar chart | "
             "ended across the pole (y0 < -0.1) | first call [s] | warm [s] | status |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['energy']:.10e} | ({r['u0']:.6f}, {r['v0']:.6f}) | {r['inner_solves']} "
                     f"({r['accepted']}) | {r['trials_in_x_chart']} | {'yes' if r['crossed_pole'] else 'no'} | "
                     f"{r['first_call_s']:.2f} | {r['warm_s']:.2f} | {r['message']} |")
    (RESULTS / f"tether_atlas{suffix}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
