"""The JAX twins of the rival laws (formsim.backends.jax_rivals, issue 18)
against ``build_protocol(scenario).control``: values to 1e-12, gradients with respect to
the gains (and the state) against central differences of the numpy laws, jit and vmap."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

import formsim as fs
from formsim.errors import FormsimError
from formsim.protocols.build import build_protocol
from helpers import extra

jax = extra("jax")
jax.config.update("jax_enable_x64", True)
JR = pytest.importorskip("formsim.backends.jax_rivals")

import jax.numpy as jnp  # noqa: E402

SCENARIOS = ("paper-a", "paper-b", "paper-b-tracking", "octahedron-3d")
CASES = [(name, law) for name in SCENARIOS for law in JR.RIVALS]
STATES = 8
#: Gains of obstacle terms only: without obstacles their derivative is 0.
OBSTACLE_GAINS = (
    "protocol.gamma",
    "protocol.olfati-saber.c1_beta",
    "protocol.olfati-saber.c2_beta",
)


def scenario(name, law, overrides=None):
    return fs.load_scenario(name, {"protocol.name": law, **(overrides or {})})


def rng_for(*labels):
    """A generator seeded by the labels, the same on every run."""
    words = [zlib.crc32(str(label).encode()) for label in labels]
    return np.random.default_rng(np.random.SeedSequence([20240618, *words]))


def states(sc, rng, count=STATES, inside=True):
    """``(t, x, v)`` samples that reach every branch: agents about the initial centroid at
    a spread of about the formation's size (α-pairs in the bump's flat part, its ramp and
    beyond), a close pair in every other state, one or two agents per state placed about
    an obstacle (from half its radius, or with ``inside`` False from just outside it,
    to past its detection radius), and times at 0, at reference knots, past the last
    knot and at random."""
    n, d = sc.positions.shape
    h = sc.formation.distances
    size = float(h.max()) if n > 1 else 1.0
    centroid = sc.positions.mean(axis=0)
    times = [0.0, sc.time.t_final]
    if sc.reference is not None and sc.reference.times is not None:
        times += [float(sc.reference.times[1]), float(sc.reference.times[-1]) + 1.0]
    out = []
    for k in range(count):
        x = centroid + rng.normal(scale=0.6 * size, size=(n, d))
        v = rng.normal(scale=1.5, size=(n, d))
        t = times[k] if k < len(times) else float(rng.uniform(0.0, sc.time.t_final))
        if sc.obstacles:
            x = x + (sc.obstacles[k % len(sc.obstacles)].center - centroid)
            for i in rng.choice(n, size=min(2, n), replace=False):
                ob = sc.obstacles[int(rng.integers(len(sc.obstacles)))]
                u = rng.normal(size=d)
                low = (
                    0.5 * ob.radius
                    if inside
                    else ob.radius + 0.1 * (ob.detection_radius - ob.radius)
                )
                rho = rng.uniform(low, 1.2 * ob.detection_radius)
                x[i] = ob.center + rho * u / np.linalg.norm(u)
        if k % 2 == 0 and n > 1:  # a close pair, in the bump's flat part
            u = rng.normal(size=d)
            x[1] = x[0] + rng.uniform(0.1, 0.3) * size * u / np.linalg.norm(u)
        out.append((t, x, v))
    return out


def assert_input_close(got, want, rtol):
    """``got == want`` to ``rtol``, each agent's row relative to its largest component
    (an agent deep in an obstacle has inputs of 1e8 that must not set another's scale)."""
    scale = np.abs(want).max(axis=-1, keepdims=True)
    scale = np.where(scale > 0, scale, 1.0)
    np.testing.assert_allclose(got / scale, want / scale, rtol=rtol, atol=rtol)


def jax_input(law, s, p, t, x, v):
    return np.asarray(JR.rival_input(law, s, p, t, jnp.asarray(x), jnp.asarray(v)))


def coverage(sc, law, samples):
    """Which branches of the numpy law the samples reach (so a match means something)."""
    prot = build_protocol(sc)
    seen = set()
    for t, x, v in samples:
        if law == "linear-consensus":
            if sc.obstacles and np.abs(prot.terms[1](x, v, t)).max() > 0:
                seen.add("obstacle")
        else:
            term = prot.terms[0]
            dq = x[None, :, :] - x[:, None, :]
            zs = (np.sqrt(1.0 + term.eps * (dq * dq).sum(-1)) - 1.0) / term.eps
            z = zs / term.r_alpha  # the bump's argument of a_ij
            off = ~np.eye(sc.n, dtype=bool)
            if np.any(off & (z < term.h_alpha)):
                seen.add("alpha-flat")
            if np.any(off & (z >= term.h_alpha) & (z <= 1)):
                seen.add("alpha-ramp")
            if np.any(off & (z > 1)):
                seen.add("alpha-beyond")
            if sc.obstacles and np.abs(term._beta(x, v, t)).max() > 0:
                seen.add("beta")
    return seen


@pytest.mark.parametrize(("name", "law"), CASES)
def test_the_jax_input_equals_the_numpy_protocol(name, law):
    sc = scenario(name, law)
    s, p = JR.rival_arrays(sc), JR.rival_params(sc)
    prot = build_protocol(sc)
    samples = states(sc, rng_for(name, law))
    for t, x, v in samples:
        want = prot.control(x, v, t)
        got = jax_input(law, s, p, t, x, v)
        assert got.shape == want.shape == (sc.n, sc.dim)
        assert np.isfinite(want).all()
        assert_input_close(got, want, 1e-12)
    seen = coverage(sc, law, samples)
    if law == "linear-consensus":
        assert seen == ({"obstacle"} if sc.obstacles else set())
    else:
        want = {"alpha-flat", "alpha-ramp", "alpha-beyond"} | ({"beta"} if sc.obstacles else set())
        assert seen == want


def test_the_reference_and_the_gamma_agent_are_mirrored_at_the_knots():
    """paper-b-tracking's schedule: before its first knot, on each knot, between and past
    the last, under both laws (the γ-agent integrates the schedule)."""
    rng = rng_for("knots")
    for law in JR.RIVALS:
        sc = scenario("paper-b-tracking", law)
        s, p = JR.rival_arrays(sc), JR.rival_params(sc)
        prot = build_protocol(sc)
        tk = sc.reference.times
        times = [0.0, 0.5 * tk[0], *tk, *(0.5 * (tk[1:] + tk[:-1])), tk[-1] + 3.0]
        x = sc.positions + rng.normal(size=sc.positions.shape)
        v = rng.normal(size=sc.positions.shape)
        for t in times:
            want = prot.control(x, v, t)
            assert_input_close(jax_input(law, s, p, t, x, v), want, 1e-12)


def test_the_params_are_scenario_keys():
    """Each gain of rival_params is a dotted key that ``--set`` accepts, and it reads back
    the scenario's value; an Olfati-Saber ``c2`` appears where the scenario gives it."""
    for name, law in CASES:
        sc = scenario(name, law)
        p = JR.rival_params(sc)
        gains = p
        want = (
            {"protocol.linear-consensus.k_p", "protocol.linear-consensus.k_v", "protocol.gamma"}
            | ({"reference.gain"} if sc.reference is not None else set())
            if law == "linear-consensus"
            else {f"protocol.olfati-saber.{k}" for k in ("c1_alpha", "c1_beta", "c1_gamma")}
        )
        assert set(gains) == want
        for key, val in gains.items():
            again = JR.rival_params(sc.with_overrides({key: 2.0 * val}))
            assert again[key] == 2.0 * val, key
        assert all(isinstance(val, float) for val in p.values())
    sc = scenario("paper-b", "olfati-saber", {"protocol.olfati-saber.c2_beta": 7.0})
    assert JR.rival_params(sc)["protocol.olfati-saber.c2_beta"] == 7.0
    assert "protocol.olfati-saber.c2_alpha" not in JR.rival_params(sc)
    # the scenario's protocol is the default; another rival may be named
    assert "protocol.gamma" in JR.rival_params(sc, "linear-consensus")


def test_a_name_that_is_not_a_rival_is_refused():
    sc = fs.load_scenario("paper-b")
    with pytest.raises(FormsimError, match="not a rival"):
        JR.rival_params(sc)
    s, p = JR.rival_arrays(sc), JR.rival_params(sc, "olfati-saber")
    with pytest.raises(FormsimError, match="not a rival"):
        JR.rival_input("paper", s, p, 0.0, sc.positions, sc.velocities)


def central(sc, overrides, h, weights, samples):
    """The central difference, step ``h``, of ``Σ_samples Σ w u`` of the numpy law, the
    scenario rebuilt with ``overrides(step)`` (dotted keys, as ``--set``)."""

    def f(step):
        prot = build_protocol(sc.with_overrides(overrides(step)))
        pairs = zip(weights, samples, strict=True)
        return sum(float((w * prot.control(x, v, t)).sum()) for w, (t, x, v) in pairs)

    return (f(h) - f(-h)) / (2.0 * h)


def shifted(key, value):
    """``step -> {key: value + step}``."""
    return lambda step: {key: value + step}


def weighted_loss(law, s, weights, samples):
    """``p -> Σ_samples Σ w u``, the scalar the gradient tests differentiate."""

    def loss(p):
        pairs = zip(weights, samples, strict=True)
        return sum((w * JR.rival_input(law, s, p, t, x, v)).sum() for w, (t, x, v) in pairs)

    return loss


@pytest.mark.parametrize(("name", "law"), CASES)
def test_gain_gradients_match_central_differences_of_the_numpy_law(name, law):
    sc = scenario(name, law)
    s, p0 = JR.rival_arrays(sc), JR.rival_params(sc)
    rng = rng_for("grad", name, law)
    samples = states(sc, rng, 4, inside=False)
    weights = [rng.normal(size=(sc.n, sc.dim)) for _ in samples]
    # the centres as jax_engine's params hold them, in place of s["centers"]
    free = {k: jnp.asarray(val) for k, val in p0.items()}
    free["obstacles.centers"] = jnp.asarray(s["centers"])
    grads = jax.grad(weighted_loss(law, s, weights, samples))(free)
    assert set(grads) == set(free)
    for key in p0:
        g = float(grads[key])
        assert np.isfinite(g), key
        fd = central(sc, shifted(key, p0[key]), 1e-4 * max(1.0, p0[key]), weights, samples)
        assert g == pytest.approx(fd, rel=1e-6, abs=1e-9 * (1.0 + abs(fd))), key
        if sc.obstacles or key not in OBSTACLE_GAINS:
            assert g != 0.0, key  # every gain acts at these states
    # the obstacle centres, component by component (obstacles[k].center)
    gc = np.asarray(grads["obstacles.centers"])
    assert gc.shape == (len(sc.obstacles), sc.dim) and np.isfinite(gc).all()
    for k, ob in enumerate(sc.obstacles):
        for m in range(sc.dim):
            unit = np.eye(sc.dim)[m]

            def over(step, k=k, c=ob.center, unit=unit):
                return {f"obstacles[{k}].center": (c + step * unit).tolist()}

            fd = central(sc, over, 1e-6, weights, samples)
            assert gc[k, m] == pytest.approx(fd, rel=1e-6, abs=1e-7 * (1.0 + abs(fd))), (k, m)
    if sc.obstacles:
        assert np.abs(gc).max() > 0  # the obstacles act at these states


@pytest.mark.parametrize("given", [False, True])
def test_an_olfati_saber_c2_derived_or_given(given):
    """With ``c2`` derived (``2 sqrt(c1)``) the ``c1`` derivative carries it, as
    ``--set c1`` does; given, ``c2`` is a gain of its own and ``c1`` moves alone."""
    extra = {"protocol.olfati-saber.c2_alpha": 1.7, "protocol.olfati-saber.c2_beta": 2.7}
    sc = scenario("paper-b", "olfati-saber", extra if given else None)
    s, p0 = JR.rival_arrays(sc), JR.rival_params(sc)
    rng = rng_for("c2", given)
    samples = states(sc, rng, 4, inside=False)
    weights = [rng.normal(size=(sc.n, sc.dim)) for _ in samples]
    grads = jax.grad(weighted_loss("olfati-saber", s, weights, samples))(
        {k: jnp.asarray(val) for k, val in p0.items()}
    )
    assert ("protocol.olfati-saber.c2_beta" in grads) is given
    assert "protocol.olfati-saber.c2_gamma" not in grads
    for key in p0:
        fd = central(sc, shifted(key, p0[key]), 1e-4 * max(1.0, p0[key]), weights, samples)
        assert float(grads[key]) == pytest.approx(fd, rel=1e-6), key


@pytest.mark.parametrize(("name", "law"), CASES)
def test_state_gradients_match_central_differences(name, law):
    """Directional derivatives in ``x`` and ``v`` (``jvp``) against central differences
    of the numpy law: the smooth branches (σ-norm, bumps, obstacle term) differentiate."""
    sc = scenario(name, law)
    s, p = JR.rival_arrays(sc), JR.rival_params(sc)
    prot = build_protocol(sc)
    rng = rng_for("jvp", name, law)
    for t, x, v in states(sc, rng, 4, inside=False):
        dx, dv = rng.normal(size=x.shape), rng.normal(size=v.shape)
        _, tangent = jax.jvp(
            lambda a, b, t=t: JR.rival_input(law, s, p, t, a, b),
            (jnp.asarray(x), jnp.asarray(v)),
            (jnp.asarray(dx), jnp.asarray(dv)),
        )
        tangent = np.asarray(tangent)
        assert np.isfinite(tangent).all()
        h = 1e-6
        fd = (prot.control(x + h * dx, v + h * dv, t) - prot.control(x - h * dx, v - h * dv, t)) / (
            2 * h
        )
        assert_input_close(tangent, fd, 1e-6)


def test_gradients_stay_finite_outside_every_detection_radius():
    """The paper obstacle term's discarded branch (beyond ``R``) and the β-agents beyond
    ``d_β``: the gradient in the state is finite and the obstacle parts are zero."""
    sc = scenario("paper-b", "linear-consensus")
    s = JR.rival_arrays(sc)
    x = sc.positions  # far from every obstacle
    v = sc.velocities
    for law in JR.RIVALS:
        p = {**JR.rival_params(sc, law), "obstacles.centers": s["centers"]}
        jac = jax.jacrev(lambda a, p=p, law=law: JR.rival_input(law, s, p, 1.0, a, v))(
            jnp.asarray(x)
        )
        assert np.isfinite(np.asarray(jac)).all()
        g = jax.grad(
            lambda c, p=p, law=law: JR.rival_input(
                law, s, {**p, "obstacles.centers": c}, 1.0, x, v
            ).sum()
        )(jnp.asarray(s["centers"]))
        np.testing.assert_array_equal(np.asarray(g), 0.0)


@pytest.mark.parametrize(("name", "law"), CASES)
def test_jit_and_vmap_over_a_batch_of_states(name, law):
    """One jitted, vmapped call over a batch of states and times equals numpy's batched
    ``control`` (which broadcasts over leading axes) and the eager call; so does a jitted
    call that takes the arrays and gains as inputs."""
    sc = scenario(name, law)
    s, p = JR.rival_arrays(sc), JR.rival_params(sc)
    samples = states(sc, rng_for("vmap", name, law), 6)
    T = np.array([t for t, _, _ in samples])
    X = np.stack([x for _, x, _ in samples])
    V = np.stack([v for _, _, v in samples])

    batched = jax.jit(
        jax.vmap(lambda t, x, v: JR.rival_input(law, s, p, t, x, v), in_axes=(0, 0, 0))
    )
    got = np.asarray(batched(jnp.asarray(T), jnp.asarray(X), jnp.asarray(V)))
    want = build_protocol(sc).control(X, V, T)
    assert got.shape == want.shape == (len(samples), sc.n, sc.dim)
    for b in range(len(samples)):
        assert_input_close(got[b], want[b], 1e-12)
    # s and p as traced inputs too (one compilation per shapes, as jax_engine's runners)
    one = jax.jit(JR.rival_input, static_argnums=0)
    for b, (t, x, v) in enumerate(samples):
        eager = jax_input(law, s, p, t, x, v)
        assert_input_close(np.asarray(one(law, s, p, t, x, v)), eager, 1e-13)
        assert_input_close(got[b], eager, 1e-13)
