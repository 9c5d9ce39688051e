r"""Gradient tuning: optax on the continuous parameters, through the MPC's implicit gradients and MJX.

The problem: minimize over the tuned parameters theta the mean over cases c of a weighted objective
J(theta) = (1 / C) sum_c sum_k w_k J_k(rollout_c(theta)) of closed-loop rollouts (MJX plant, the MPC
of :mod:`jaxguide.mpc` differentiated implicitly through its KKT conditions).  The parameters are
bounded by reparametrization, theta = T(z) with z unconstrained (:class:`Reparam`):

=================================  =====================================================  ======================
tuned name                          T(z)                                                   range it guarantees
=================================  =====================================================  ======================
scalar with an interval (a, b)      a + (b - a) sigmoid(z)                                 (a, b)
scalar with a lower bound a         a + softplus(z)                                        (a, inf)
any scalar with a factor range      lo + (hi - lo) sigmoid(z) (inside the spec's range)    (lo, hi)
``mu16-mu15``                       mu16 = mu15 + softplus(z)                              mu16 > mu15
``mu17/max``                        mu17 = sigmoid(z) max_mu17(base)                       inside the tilt polygon
``R_r``, ``R_l``, ``R_rf``          diag(softplus(z)) (z f[3] or f[4]; off-diagonals 0)    positive definite
``hurwitz_r``, ``hurwitz_psi``      gains of prod_i (s + softplus(z_i)) (z f[4] / f[2])    Hurwitz (real poles)
=================================  =====================================================  ======================

Only parameters that reach the objective differentiably can be tuned (:data:`DIFFERENTIABLE`):
the planner's, the polytope's (Bubble Bath runs under ``stop_gradient``: polytopes are constants of
the gradient, whatever the parameters do to them), thresholds and shape-fixing counts cannot.  With
``polytopes="recorded"`` the polytopes of a forward run at the current iterate are held fixed during
the differentiated run (``sims.closed_loop`` ``corridors="recorded"``), so the gradient is that of a
smooth function (what finite differences check); ``"live"`` (default) rebuilds them every step
(under stop_gradient) as the forward rollout does.

Each step: one jitted, vmapped ``value_and_grad`` per plant model of the case set (cases sharing a
plant run as one batch); truncated horizons (``truncate`` = K: the state enters each window of K MPC
steps under stop_gradient, the parameters do not), ``optax.clip_by_global_norm``,
``optax.apply_if_finite`` (a non-finite loss or gradient skips the step; skipped steps are counted
and reported), a checkpoint after each step (resumed when the configuration matches) and a tqdm bar.
The differentiable objectives are those of :mod:`tuning.objectives` with a JAX form (tracking,
effort, exposure); a diverged member adds ``FAIL_PENALTY`` (a constant: no gradient).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import pickle
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.params import SPEC_BY_NAME, ParameterError, Params, max_mu17, validate
from tuning import objectives as objm

#: float parameters that reach the closed-loop objective differentiably (the MPC's cost, reference and
#: constraint offsets), plus the coupled and vector handles of the module docstring
SCALARS = ("mu13", "mu14", "mu15", "mu18", "q_psi", "nu_dis", "psi_max", "terminal_penalty", "elastic_penalty",
           "clip_floor")
COUPLED = ("mu16-mu15", "mu17/max")
VECTORS = {"R_r": 3, "R_l": 4, "R_rf": 3, "hurwitz_r": 4, "hurwitz_psi": 2}
DIFFERENTIABLE = SCALARS + COUPLED + tuple(VECTORS)
_INDIRECT = {"mu16": "mu16-mu15", "mu17": "mu17/max"}


def _interval(bound: str) -> tuple[float, float]:
    """(lo, hi) of a spec's bound text ("> 0", ">= 1", "(0, 1]", "(0, pi]"); open or closed alike."""
    num = lambda t: {"pi": math.pi, "pi/2": math.pi / 2}.get(t.strip(), None) or float(t)
    b = bound.strip()
    if not b:
        return -math.inf, math.inf
    if b[0] in "<>":
        x = num(b.lstrip("<>="))
        return (x, math.inf) if b[0] == ">" else (-math.inf, x)
    lo, hi = b[1:-1].split(",")
    return num(lo), num(hi)


def _softplus_inv(y):
    y = np.asarray(y, float)
    return np.where(y > 30, y, np.log(np.expm1(np.maximum(y, 1e-300))))


def _logit(u):
    u = np.asarray(u, float)
    return np.log(u) - np.log1p(-u)


def _poly_gains(poles):
    """Gains [a_0..a_{n-1}] of x^(n) = sum a_k x^(k) whose polynomial s^n - sum a_k s^k has roots -poles."""
    c = jnp.ones((1,), poles.dtype)
    for p in poles:  # multiply by (s + p), coefficients high to low
        c = jnp.concatenate([c, jnp.zeros((1,), c.dtype)]) + jnp.concatenate([jnp.zeros((1,), c.dtype), p * c])
    return -c[1:][::-1]


@dataclass(frozen=True)
class Handle:
    """How one tuned name maps z to the parameter: ``kind`` (sigmoid, softplus, gap, frac, diag, poles),
    bounds (lo, hi) of the sigmoid / the offset of softplus, size of z and the range text for errors."""

    name: str
    kind: str
    lo: float
    hi: float
    size: int
    text: str


def handle(name: str, base: Params, range_=None) -> Handle:
    """The :class:`Handle` of ``name`` (a :data:`DIFFERENTIABLE` name), with an optional factor range (lo, hi).

    Raises:
        ParameterError: an unknown name, a parameter that is not continuous or not differentiable through the
            closed loop, or a factor range outside the parameter's own range; the message names both ranges.
    """
    if name in _INDIRECT:
        raise ParameterError(f"gradient: tune {name!r} through the coupled name {_INDIRECT[name]!r} (keeps its "
                             f"constraint {SPEC_BY_NAME[name].range} by reparametrization)", name=name)
    if name not in DIFFERENTIABLE:
        if name in SPEC_BY_NAME:
            s = SPEC_BY_NAME[name]
            why = ("is not continuous (a count, switch or integer leaf)" if s.kind != "float" and s.kind != "array"
                   else "does not reach the objective differentiably (planner / polytope parameters run under "
                   "stop_gradient; thresholds and time steps are not differentiated)")
            raise ParameterError(f"gradient: parameter {name} ({s.meaning}, range {s.range}) {why}; differentiable: "
                                 f"{', '.join(DIFFERENTIABLE)}", name=name)
        raise ParameterError(f"gradient: unknown parameter {name!r}; differentiable: {', '.join(DIFFERENTIABLE)}",
                             name=name)
    if name in VECTORS:
        kind = "poles" if name.startswith("hurwitz") else "diag"
        text = "Hurwitz, real poles (softplus)" if kind == "poles" else "diagonal, positive (softplus)"
        if range_ is not None:
            raise ParameterError(f"gradient: {name} takes no factor range (its reparametrization is {text})", name=name)
        return Handle(name, kind, 0.0, math.inf, VECTORS[name], text)
    if name == "mu16-mu15":
        lo, hi, kind = 0.0, math.inf, "gap"
    elif name == "mu17/max":
        lo, hi, kind = 0.0, 1.0, "frac"
    else:
        lo, hi = _interval(SPEC_BY_NAME[name].bound)
        kind = "sigmoid" if math.isfinite(hi) else "softplus"
    if range_ is not None:
        rlo, rhi = (float(x) for x in range_)
        if not (lo <= rlo < rhi <= hi):
            raise ParameterError(f"gradient: factor range [{rlo}, {rhi}] of {name} leaves its range ({lo}, {hi})",
                                 name=name)
        lo, hi = rlo, rhi
        kind = {"gap": "gap_range"}.get(kind, "sigmoid" if kind != "frac" else "frac")
    text = f"({lo:g}, {hi:g})"
    return Handle(name, kind, lo, hi, 1, text)


class Reparam:
    """theta = T(z) for the tuned names over ``base`` (module docstring); z is a dict name -> f[size].

    Args:
        base: :class:`jaxguide.Params` (the untuned parameters, and the initial point).
        names: tuned names (:data:`DIFFERENTIABLE`).
        ranges: optional {name: (lo, hi)} factor ranges (a sigmoid onto them).
        init: optional {name: value} initial values (default: the base's).
    """

    def __init__(self, base: Params, names, ranges=None, init=None):
        names = list(names)
        if not names:
            raise ParameterError("gradient: no parameters to tune (give at least one of " + ", ".join(DIFFERENTIABLE)
                                 + ")")
        if len(set(names)) != len(names):
            raise ParameterError(f"gradient: a tuned name is listed twice in {names}")
        ranges = dict(ranges or {})
        self.base = validate(base)
        self.handles = {n: handle(n, base, ranges.get(n)) for n in names}
        self.mu17_max = max_mu17(base) if "mu17/max" in names else None
        self.init_values = {n: self._base_value(n) if (init or {}).get(n) is None else init[n] for n in names}
        self.z0 = {n: jnp.asarray(self._inverse(n, v)) for n, v in self.init_values.items()}

    def _base_value(self, n):
        g = self.base.guidance
        if n == "mu16-mu15":
            return float(g.mu16) - float(g.mu15)
        if n == "mu17/max":
            return float(g.mu17) / max(self.mu17_max, 1e-12)
        v = np.asarray(getattr(g, n), float)
        return float(v) if v.ndim == 0 else v

    def _inverse(self, n, v):
        h = self.handles[n]
        a = np.asarray(v, float)
        if not np.all(np.isfinite(a)):
            raise ParameterError(f"gradient: initial value of {n} = {a.tolist()} is not finite; range {h.text}", name=n)
        if h.kind == "diag":
            if a.shape != (h.size, h.size) or not np.allclose(a, np.diag(np.diag(a))) or not np.all(np.diag(a) > 0):
                raise ParameterError(f"gradient: initial {n} = {a.tolist()} must be a diagonal {h.size}x{h.size} "
                                     f"matrix with positive diagonal ({h.text})", name=n)
            return _softplus_inv(np.diag(a))
        if h.kind == "poles":
            poly = np.concatenate([[1.0], -a[::-1]])
            r = np.roots(poly)
            scale = max(1.0, float(np.max(np.abs(r))))
            if np.any(np.abs(r.imag) > 1e-3 * scale) or np.any(r.real >= 0):
                raise ParameterError(f"gradient: initial {n} = {a.tolist()} must have real negative poles (got "
                                     f"{np.round(r, 4).tolist()}); range {h.text}", name=n)
            poles = np.sort(-r.real)
            if np.ptp(poles) < 1e-3 * scale:  # a repeated pole (np.roots splits it by ~1e-4): the exact mean
                poles = np.full_like(poles, -a[-1] / len(poles))
            return _softplus_inv(poles)
        x = float(a)
        if not h.lo < x < h.hi:
            raise ParameterError(f"gradient: initial value {n} = {x} must lie strictly inside {h.text} (the open "
                                 f"interval of its {h.kind} reparametrization; give a factor range or another start)",
                                 name=n, value=x)
        if h.kind in ("sigmoid", "frac"):
            return np.atleast_1d(_logit((x - h.lo) / (h.hi - h.lo)))
        return np.atleast_1d(_softplus_inv(x - h.lo))

    def values(self, z):
        """{name: value} (traceable): scalars f[], matrices f[n, n], gains f[n]."""
        out = {}
        for n, h in self.handles.items():
            zz = jnp.asarray(z[n])
            if h.kind == "diag":
                out[n] = jnp.diag(jax.nn.softplus(zz))
            elif h.kind == "poles":
                out[n] = _poly_gains(jax.nn.softplus(zz))
            elif h.kind in ("sigmoid", "frac", "gap_range"):
                out[n] = h.lo + (h.hi - h.lo) * jax.nn.sigmoid(zz[0])
            else:
                out[n] = h.lo + jax.nn.softplus(zz[0])
        return out

    def params(self, z) -> Params:
        """The full :class:`jaxguide.Params` at z (traceable; the coupled names applied after the plain ones)."""
        vals = self.values(z)
        plain = {n: v for n, v in vals.items() if n not in COUPLED}
        p = self.base.replace(**plain) if plain else self.base
        kw = {}
        if "mu16-mu15" in vals:
            kw["mu16"] = p.guidance.mu15 + vals["mu16-mu15"]
        if "mu17/max" in vals:
            kw["mu17"] = vals["mu17/max"] * self.mu17_max
        return p.replace(**kw) if kw else p

    def host_values(self, z) -> dict:
        """{name: float or list} of z (for reports and factor-style outputs)."""
        return {n: np.asarray(v).tolist() for n, v in self.values(jax.tree_util.tree_map(jnp.asarray, z)).items()}


# ----------------------------------------------------------------------------------------------
# the loss over one batch of cases sharing a plant


def initial_states(loop, base: Params, cases, idx, plant, polytopes=None):
    """The batched :class:`sims.closed_loop.LoopState` at time 0 of the cases ``idx`` (sharing ``plant``), wind
    applied; its parameters are replaced by the iterate's inside the loss (the reset reads no tuned field)."""
    import dataclasses as dc

    from tuning.cases import apply_wind

    c0 = cases[idx[0]]
    lp = dc.replace(loop, plant=plant)
    st = lp.reset(base, np.stack([cases[i].x0 for i in idx]), c0.traj, c0.world, params_axis=None,
                  polytopes=polytopes)
    return dc.replace(st, plant=apply_wind(plant, st.plant, np.stack([cases[i].wind for i in idx])))


def case_losses(loop, reparam: Reparam, weights: dict, z, plant, state0, steps: int, truncate: int | None = None):
    """Per-case objective f[B] of a batch of B cases sharing ``plant``, trajectory and world (traceable in z).

    Args:
        loop: ``sims.closed_loop.ClosedLoop`` (its plant is replaced by ``plant``, an argument, so one
            executable serves every plant model of equal shapes).
        z: the reparametrization's unconstrained variables; state0: :func:`initial_states`.
        steps: MPC steps; truncate: K (gradient windows of K MPC steps) or None (through the whole run).
    Returns:
        (f[B] weighted objective per case, aux dict: per-objective f[B], diverged bool[B]).
    """
    from jaxguide.status import Status

    loop = dataclasses.replace(loop, plant=plant)
    p = reparam.params(z)
    state = dataclasses.replace(state0, params=p)
    K = steps if not truncate else int(truncate)
    recs, done = [], 0
    while done < steps:
        n = min(K, steps - done)
        if done:  # the state enters the window under stop_gradient; the parameters stay live
            state = dataclasses.replace(jax.lax.stop_gradient(state), params=p)
        state, rec = loop.run(state, n)
        recs.append(rec)
        done += n
    rec = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a, axis=1), *recs) if len(recs) > 1 else recs[0]
    wp = state0.waypoints  # rows past the length repeat the last waypoint: zero-length segments, same distances
    per = {}
    for k in weights:
        fn = objm.OBJECTIVES[k].jax_fn
        per[k] = jax.vmap(lambda r, fn=fn: fn(r, wp, p, world=state0.world))(rec)
    diverged = (state.status & int(Status.DIVERGED)) != 0
    total = sum(w * per[k] for k, w in weights.items()) + objm.FAIL_PENALTY * diverged
    return total, {**per, "diverged": diverged}


def check_objective(weights: dict) -> None:
    """Every objective term must have a JAX form; else a ParameterError naming it and the allowed ones."""
    ok = [n for n, o in objm.OBJECTIVES.items() if o.differentiable]
    bad = [k for k in weights if k not in ok]
    if bad:
        raise ParameterError(f"gradient: objective {bad[0]!r} is not differentiable; allowed terms: {', '.join(ok)}",
                             name=bad[0])


@dataclass
class GradientResult:
    """Outcome of :func:`tune_gradient`.

    Attributes:
        values: {name: value} at the best iterate (the least loss seen); z: its unconstrained variables.
        params: :class:`jaxguide.Params` there; history: one dict per step (loss, grad norm, values, finite).
        skipped: steps ``optax.apply_if_finite`` skipped (non-finite loss or gradient).
        best_loss, initial_loss: losses (objective units); steps_run: steps done in this call (after resume).
        timing: wall / CPU seconds, per value_and_grad and compile; resumed_from: the step a checkpoint gave.
    """

    values: dict
    z: dict
    params: Params
    history: list
    skipped: int
    best_loss: float
    initial_loss: float
    steps_run: int
    timing: dict
    resumed_from: int = 0


def _groups(cases):
    g: dict = {}
    for i, c in enumerate(cases):
        g.setdefault((c.plant_key, id(c.world), id(c.traj), c.steps), []).append(i)
    return list(g.values())


_JITTED: dict = {}


def _jitted(loop, held, rec_loop, reparam, weights, steps, truncate):
    def total(z, plant, state0):
        lp = held if state0.recorded is not None else loop
        v, aux = case_losses(lp, reparam, weights, z, plant, state0, steps, truncate)
        return jnp.sum(v), (v, aux)

    @jax.jit
    def record(z, plant, state0):
        lp = dataclasses.replace(rec_loop, plant=plant)
        return lp.run(dataclasses.replace(state0, params=reparam.params(z)), steps)[1].poly

    return jax.jit(jax.value_and_grad(total, has_aux=True)), jax.jit(total), record


def make_value_and_grad(reparam: Reparam, weights: dict, cases, *, mpc=None, corridors: str = "bubble_bath",
                        truncate: int | None = None, polytopes: str = "live"):
    """``vg(z) -> (mean loss, grad dict, aux)`` over the cases: one jitted vmapped value_and_grad per plant group.

    Also returns ``forward(z) -> (mean loss, aux)`` (the same program without the gradient) as ``vg.forward``.
    """
    import jaxguide as jg
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop
    from tuning.cases import plant_vehicle

    check_objective(weights)
    if polytopes not in ("live", "recorded"):
        raise ParameterError(f"gradient: polytopes {polytopes!r} is not one of live, recorded", name="polytopes")
    mpc = jg.MPC() if mpc is None else mpc
    groups = _groups(cases)
    plants = [quad.mjx_plant(plant_vehicle(reparam.base.vehicle, cases[idx[0]])) for idx in groups]
    loop = ClosedLoop(plants[0], mpc, corridors=corridors)
    rec_loop = ClosedLoop(plants[0], mpc, corridors=corridors, record_polytopes=True)
    held = ClosedLoop(plants[0], mpc, corridors="recorded")
    states = [initial_states(loop, reparam.base, cases, idx, pl) for idx, pl in zip(groups, plants, strict=True)]
    n, steps = len(cases), cases[0].steps

    key = (reparam.base.to_json(indent=None), tuple(reparam.handles.items()), reparam.mu17_max,
           tuple(sorted(weights.items())), repr(mpc), corridors, truncate, steps)
    if key not in _JITTED:  # one compile per configuration, whatever the start point (a new Reparam)
        _JITTED[key] = _jitted(loop, held, rec_loop, reparam, weights, steps, truncate)
    vg_j, fw_j, record = _JITTED[key]

    def held_state(gi, polys):
        return initial_states(held, reparam.base, cases, groups[gi], plants[gi], polytopes=polys)

    def _join(parts):
        per = np.zeros(n)
        aux = {}
        for idx, (v, a) in parts:
            per[idx] = np.asarray(v)
            for k, x in a.items():
                aux.setdefault(k, np.zeros(n, np.asarray(x).dtype))[idx] = np.asarray(x)
        return per, aux

    def vg(z):
        g_tot, parts, val = None, [], 0.0
        for gi, idx in enumerate(groups):
            st = states[gi] if polytopes == "live" else held_state(gi, record(z, plants[gi], states[gi]))
            (v, va), g = vg_j(z, plants[gi], st)
            val += float(v)
            parts.append((idx, va))
            g_tot = g if g_tot is None else jax.tree_util.tree_map(jnp.add, g_tot, g)
        per, aux = _join(parts)
        return val / n, jax.tree_util.tree_map(lambda a: np.asarray(a) / n, g_tot), {"per_case": per, **aux}

    def forward(z, held_polys=None):
        """(mean loss, aux) at z; ``held_polys`` (from ``vg.recorded``) holds those polytopes fixed."""
        parts, val = [], 0.0
        for gi, idx in enumerate(groups):
            st = states[gi] if held_polys is None else held_state(gi, held_polys[gi])
            v, va = fw_j(z, plants[gi], st)
            val += float(v)
            parts.append((idx, va))
        per, aux = _join(parts)
        return val / n, {"per_case": per, **aux}

    def recorded(z):
        """[Records.poly per plant group] of a forward run at z (finite differences with polytopes held)."""
        return [record(z, plants[gi], states[gi]) for gi in range(len(groups))]

    vg.forward, vg.recorded, vg.n_groups = forward, recorded, len(groups)
    return vg


def _config_hash(reparam, weights, cases, cfg) -> str:
    h = hashlib.sha256()
    h.update(reparam.base.to_json(indent=None).encode())
    h.update(json.dumps([sorted(reparam.handles), {k: np.asarray(v).tolist() for k, v in reparam.init_values.items()},
                         weights, [[c.name, c.seed, c.steps, c.plant_key] for c in cases], cfg], sort_keys=True,
                        default=str).encode())  # fmt: skip
    return h.hexdigest()[:16]


def tune_gradient(base: Params, names, cases, objective="tracking", *, steps: int = 20, lr: float = 0.1,
                  clip: float = 1.0, truncate: int | None = None, polytopes: str = "live", ranges=None, init=None,
                  optimizer: str = "adam", checkpoint=None, progress: bool = True, mpc=None,
                  corridors: str = "bubble_bath", max_consecutive_errors: int = 5, callback=None) -> GradientResult:
    """Gradient descent (optax) on the named parameters over the cases (module docstring).

    Args:
        base: :class:`jaxguide.Params`, the start and the untuned fields.
        names: tuned names (:data:`DIFFERENTIABLE`); ranges / init: optional factor ranges and start values.
        cases: list of :class:`tuning.cases.Case` (same trajectory, world and MPC steps).
        objective: a spec such as ``"tracking"`` or ``"exposure+tracking"`` (terms with a JAX form).
        steps: optimizer steps (>= 1); lr: learning rate (> 0) on z; clip: global-norm gradient clip (> 0).
        truncate: gradient windows of ``truncate`` MPC steps (None: the whole rollout).
        polytopes: "live" (rebuilt every MPC step, under stop_gradient) or "recorded" (held fixed at the iterate's).
        optimizer: "adam" or "sgd".
        checkpoint: a file (pickle) written after every step; a rerun with the same configuration resumes.
        callback: ``callback(step, loss, values)`` after every step.
    Returns:
        :class:`GradientResult` (the best iterate: the least loss seen, the start included).
    """
    import optax
    from tqdm.auto import tqdm

    weights = objm.parse(objective) if isinstance(objective, str) else dict(objective)
    if not (isinstance(steps, int) and steps >= 1):
        raise ParameterError(f"gradient: steps = {steps!r} must be an integer >= 1", name="steps")
    for k, v in (("lr", lr), ("clip", clip)):
        if not (np.isfinite(v) and v > 0):
            raise ParameterError(f"gradient: {k} = {v} must be a finite number > 0", name=k)
    if truncate is not None and not (isinstance(truncate, int) and truncate >= 1):
        raise ParameterError(f"gradient: truncate = {truncate!r} must be an integer >= 1 MPC steps or None",
                             name="truncate")
    if optimizer not in ("adam", "sgd"):
        raise ParameterError(f"gradient: optimizer {optimizer!r} is not one of adam, sgd", name="optimizer")
    cases = list(cases)
    if not cases or len({(id(c.world), id(c.traj), c.steps) for c in cases}) != 1:
        raise ParameterError("gradient: cases must be a non-empty list sharing one world, trajectory and step count")
    rp = Reparam(base, names, ranges, init)
    vg = make_value_and_grad(rp, weights, cases, mpc=mpc, corridors=corridors, truncate=truncate, polytopes=polytopes)
    opt = optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(clip),
                                            optax.adam(lr) if optimizer == "adam" else optax.sgd(lr)),
                                max_consecutive_errors)  # fmt: skip
    z = {k: jnp.asarray(v) for k, v in rp.z0.items()}
    state = opt.init(z)
    cfg = [steps, lr, clip, truncate, polytopes, optimizer, corridors, repr(mpc)]
    digest = _config_hash(rp, weights, cases, cfg)
    history, start, best = [], 0, None
    ck = pathlib.Path(checkpoint) if checkpoint else None
    if ck is not None and ck.exists():
        with open(ck, "rb") as f:
            d = pickle.load(f)
        if d.get("hash") == digest:
            z = {k: jnp.asarray(v) for k, v in d["z"].items()}
            state = jax.tree_util.tree_map(jnp.asarray, d["opt_state"])
            history, start, best = d["history"], d["step"], d["best"]
    t0, c0 = time.perf_counter(), time.process_time()
    t_vg = []
    bar = tqdm(total=steps, initial=start, desc="gradient", unit="step", disable=not progress)
    for it in range(start, steps + 1):
        ts = time.perf_counter()
        loss, g, aux = vg(z)
        t_vg.append(time.perf_counter() - ts)
        gn = float(np.sqrt(sum(float(np.sum(np.asarray(a) ** 2)) for a in jax.tree_util.tree_leaves(g))))
        finite = bool(np.isfinite(loss) and np.isfinite(gn))
        vals = rp.host_values(z)
        rec = {"step": it, "loss": float(loss), "grad_norm": gn, "finite": finite, "values": vals,
               "per_case": aux["per_case"].tolist(), "diverged": int(np.sum(aux["diverged"])), "vg_s": t_vg[-1]}
        history.append(rec)
        if finite and (best is None or loss < best["loss"]):
            best = {"loss": float(loss), "z": {k: np.asarray(v) for k, v in z.items()}, "step": it}
        if callback is not None:
            callback(it, float(loss), vals)
        if it == steps:  # the last evaluation needs no update
            break
        upd, state = opt.update(g, state, z)
        z = optax.apply_updates(z, upd)
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss):.4g}", gnorm=f"{gn:.3g}")
        if ck is not None:
            tmp = ck.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                pickle.dump({"hash": digest, "z": {k: np.asarray(v) for k, v in z.items()}, "step": it + 1,
                             "opt_state": jax.tree_util.tree_map(np.asarray, state), "history": history,
                             "best": best}, f)  # fmt: skip
            tmp.replace(ck)
    bar.close()
    skipped = int(np.asarray(state.total_notfinite))
    if best is None:
        raise FloatingPointError(f"gradient: no finite loss in {len(history)} evaluations (skipped {skipped} steps); "
                                 "lower lr, raise truncate's effect (shorter windows) or check the start")
    zb = {k: jnp.asarray(v) for k, v in best["z"].items()}
    timing = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
              "first_vg_s": t_vg[0] if t_vg else None,
              "median_vg_s": float(np.median(t_vg[1:])) if len(t_vg) > 1 else None,
              "value_and_grad_calls": len(t_vg), "groups": vg.n_groups}  # fmt: skip
    return GradientResult(rp.host_values(zb), best["z"], rp.params(zb), history, skipped, best["loss"],
                          history[0]["loss"], len(t_vg), timing, start)
