"""The JAX engine's speed beside the numba backend's, measured in one process and run.

    python benchmarks/bench_jax.py [--runs 64] [--json FILE] [--part all|network]

What it times (every figure a median of ``--repeats`` calls after the first, the first
call's time reported as its own row: tracing and XLA compilation included):

* ``simulate(paper-b, 30 s)`` end to end (the Result with every metric), jax against
  numba, for dopri5 (the built-in) and rk4 (dt 0.01);
* ``simulate_batch`` of ``--runs`` perturbed paper-b starts, end to end, jax against
  numba: rk4 as one ``vmap`` per block, dopri5 run by run (the CPU rule of
  ``jax_engine.lockstep``) and, forced, as one ``vmap``;
* ``value_and_grad`` of the final formation error in ``protocol.a`` and
  ``protocol.beta`` (30 s), and the compiled program's temporary memory
  (``Compiled.memory_analysis()``) with and without a checkpoint per step;
* the same ``simulate`` with sampled and with delayed links (:data:`NETWORKS`), and
  ``value_and_grad`` through them with its memory.

Needs the optional extra (``pip install 'formsim[jax]'``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from functools import partial

import numpy as np


def _median(f, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _first(f) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--part", choices=("all", "network"), default="all")
    args = ap.parse_args(argv)

    import jax

    import formsim as fs
    from formsim.backends import jax_engine as J

    rows: list[tuple[str, float, str]] = []

    def row(name, value, unit):
        rows.append((name, value, unit))
        print(f"{name:<62} {value:>10.4g} {unit}", flush=True)

    fs.simulate(fs.load_scenario("paper-b", {"time.t_final": 1.0}), backend="numba")  # load
    if args.part == "network":
        _network_rows(fs, J, jax, row, args.repeats)
        return _report(args, jax, rows)
    rng = np.random.default_rng(np.random.SeedSequence(2026))
    for method in ("dopri5", "rk4"):
        sc = fs.load_scenario("paper-b", {"time.t_final": 30.0, "time.method": method})
        row(
            f"simulate {method}: jax first call (trace + compile + run)",
            _first(lambda sc=sc: fs.simulate(sc, backend="jax")),
            "s",
        )
        jx = _median(lambda sc=sc: fs.simulate(sc, backend="jax"), args.repeats)
        nb = _median(lambda sc=sc: fs.simulate(sc, backend="numba"), args.repeats)
        row(f"simulate {method}: jax, compiled", jx, "s")
        row(f"simulate {method}: numba", nb, "s")
        row(f"simulate {method}: jax / numba", jx / nb, "x")
        x0 = sc.positions + rng.normal(scale=0.2, size=(args.runs, *sc.positions.shape))
        v0 = np.repeat(sc.velocities[None], args.runs, axis=0)
        modes = [("auto", None)] if method == "rk4" else [("run by run", False), ("vmap", True)]
        for label, force in modes:
            real = J.lockstep
            if force is not None:
                J.lockstep = lambda run, force=force: force
            try:
                batch = partial(fs.simulate_batch, sc, x0, v0, backend="jax")
                row(f"batch {method} ({label}): jax first call", _first(batch), "s")
                jx = _median(batch, args.repeats)
            finally:
                J.lockstep = real
            nb = _median(partial(fs.simulate_batch, sc, x0, v0, backend="numba"), args.repeats)
            row(f"batch {method} ({label}): jax runs/s", args.runs / jx, "runs/s")
            row(f"batch {method} ({label}): numba runs/s", args.runs / nb, "runs/s")
            row(f"batch {method} ({label}): jax / numba throughput", nb / jx, "x")
    for method in ("dopri5", "rk4"):
        sc = fs.load_scenario("paper-b", {"time.t_final": 30.0, "time.method": method})
        keys = ("protocol.a", "protocol.beta")
        row(
            f"value_and_grad {method}: first call",
            _first(partial(J.value_and_grad, sc, "formation_error", keys)),
            "s",
        )
        row(
            f"value_and_grad {method}: compiled",
            _median(partial(J.value_and_grad, sc, "formation_error", keys), args.repeats),
            "s",
        )
        run = J.prepare(sc)
        out = J.solve_run(run)
        pad, idx = J._padded(out["steps"], run.t)
        row(f"value_and_grad {method}: accepted steps", float(out["steps"].size), "steps")
        free = {k: jax.numpy.asarray(run.params[k]) for k in keys}
        for ck in (True, False):
            fn = _gradient_program(J, run, ck)
            mem = fn.lower(J._arrays(run), run.params, free, pad, idx).compile()
            temp = mem.memory_analysis().temp_size_in_bytes
            row(f"value_and_grad {method}: temporary memory, checkpoint={ck}", temp / 2**20, "MiB")
    _network_rows(fs, J, jax, row, args.repeats)
    return _report(args, jax, rows)


def _report(args, jax, rows) -> dict:
    """The rows with the machine's facts, written to ``--json`` if given."""
    info = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "runs": args.runs,
        "rows": [{"name": n, "value": v, "unit": u} for n, v, u in rows],
    }
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(info, f, indent=2)
    return info


#: The networks timed (docs/equations.md §11.1-11.4), on paper-b for 30 s.
NETWORKS = {
    "sampled links (T_s 0.1 s, 20% loss)": {"network.period": 0.1, "network.loss": 0.2},
    "delayed links (0.2 s)": {"network.delay": 0.2},
}


def _network_rows(fs, J, jax, row, repeats: int) -> None:
    """``simulate`` with a network, jax against numba, and ``value_and_grad`` through it
    with the temporary memory of its compiled program (the delay history kept once per
    checkpointed step, held to what the run used: ``jax_engine._ring_for``)."""
    for label, net in NETWORKS.items():
        for method in ("dopri5", "rk4"):
            sc = fs.load_scenario("paper-b", {"time.t_final": 30.0, "time.method": method, **net})
            name = f"network {label} {method}"
            row(
                f"{name}: jax first call", _first(lambda sc=sc: fs.simulate(sc, backend="jax")), "s"
            )
            jx = _median(lambda sc=sc: fs.simulate(sc, backend="jax"), repeats)
            nb = _median(lambda sc=sc: fs.simulate(sc, backend="numba"), repeats)
            row(f"{name}: simulate, jax compiled", jx, "s")
            row(f"{name}: simulate, numba", nb, "s")
            row(f"{name}: jax / numba", jx / nb, "x")
            if method != "rk4":
                continue
            keys = ("protocol.a", "protocol.beta")
            grad = partial(J.value_and_grad, sc, "formation_error", keys)
            grad()
            row(f"{name}: value_and_grad, compiled", _median(grad, repeats), "s")
            run = J.prepare(sc)
            out = J.solve_run(run)
            pad, idx = J._padded(out["steps"], run.t)
            ring = J._ring_for(run, out["steps"])
            free = {k: jax.numpy.asarray(run.params[k]) for k in keys}
            fn = J._gradient(run, "formation_error", tuple(sorted(free)), ring)
            mem = fn.lower(J._arrays(run), run.params, free, pad, idx).compile()
            temp = mem.memory_analysis().temp_size_in_bytes / 2**20
            row(f"{name}: value_and_grad temporary memory ({out['steps'].size} steps)", temp, "MiB")


def _gradient_program(J, run, checkpoint: bool):
    """The jitted value and gradient of the formation error, with or without a
    checkpoint per step (as ``jax_engine._gradient``, for its memory figure)."""
    import jax

    from formsim.backends.jax_solve import replay

    n, d = run.n, run.d

    def loss(free, s, p, pad, idx):
        q = dict(p, **free)
        fun = J._rhs(s, q, run.kernel, run.law, n, d)
        y0 = jax.numpy.concatenate([q["agents.positions"].ravel(), q["agents.velocities"].ravel()])
        ys = replay(fun, s["t"][0], y0, pad, run.method, idx, s["t"], checkpoint)[0]
        xs = ys[:, : n * d].reshape(-1, n, d)
        return J._metric(run, "formation_error", s["t"], xs, None, None, q)

    return jax.jit(lambda s, p, free, pad, idx: jax.value_and_grad(loss)(free, s, p, pad, idx))


if __name__ == "__main__":
    main()
